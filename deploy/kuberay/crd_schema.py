"""The RayJob schema our manifest is checked against, cut from KubeRay's CRD.

    python deploy/kuberay/crd_schema.py ray.io_rayjobs.yaml v1.7.0 > deploy/kuberay/rayjob.schema.json

reads a KubeRay release's `ray-operator/config/crd/bases/ray.io_rayjobs.yaml` and writes the
`ray.io/v1` openAPIV3Schema without `status` (the operator writes it) and with each embedded
pod template replaced by a marker: the templates are checked against the Kubernetes API's own
PodTemplateSpec (the `kubernetes` package's models), and three copies of that schema would
make the file ten times larger. Rerun it when the manifest moves to another KubeRay release.
"""
from __future__ import annotations

import json
import sys

import yaml

POD_TEMPLATE = {"type": "object", "x-kubernetes-preserve-unknown-fields": True,
                "x-decadqn-checked-as": "V1PodTemplateSpec"}
# Where RayJob embeds a core/v1 PodTemplateSpec.
POD_TEMPLATES = ("spec.submitterPodTemplate", "spec.rayClusterSpec.headGroupSpec.template",
                 "spec.rayClusterSpec.workerGroupSpecs[].template")


def _at(schema: dict, path: str) -> tuple[dict, str]:
    node = schema
    *parents, leaf = path.split(".")
    for part in parents:
        node = node["properties"][part.removesuffix("[]")]
        if part.endswith("[]"):
            node = node["items"]
    return node["properties"], leaf


def cut(crd: dict, source: str) -> dict:
    (version,) = [v for v in crd["spec"]["versions"] if v["name"] == "v1"]
    schema = json.loads(json.dumps(version["schema"]["openAPIV3Schema"]))
    schema["properties"].pop("status", None)
    for path in POD_TEMPLATES:
        props, leaf = _at(schema, path)
        if leaf not in props:
            raise SystemExit(f"{source}: no {path} in the v1 schema")
        props[leaf] = POD_TEMPLATE
    return {"source": source, "group": crd["spec"]["group"], "kind": crd["spec"]["names"]["kind"],
            "version": "v1", "pod_templates": list(POD_TEMPLATES), "schema": schema}


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    path, release = argv
    with open(path) as f:
        crd = yaml.safe_load(f)
    source = f"ray-project/kuberay {release} ray-operator/config/crd/bases/ray.io_rayjobs.yaml (Apache-2.0)"
    json.dump(cut(crd, source), sys.stdout, indent=1, sort_keys=True)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
