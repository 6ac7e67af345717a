"""deploy/ray and deploy/kuberay: they parse and hold what a cluster run needs."""
from __future__ import annotations

import json
import re
import shlex
import sys

from ci_deps import import_or_missing
from obs_helpers import ROOT
import pytest
import ray
import yaml

from services.launch import sweep as S

pytestmark = pytest.mark.timeout(60)
KUBERAY = ROOT / "deploy" / "kuberay"
IMAGE_DIR = "/home/ray/decadqn"  # where the Dockerfile puts the project


IMAGES = {"DECADQN_IMAGE": "registry.example.com/team/decadqn:0.1.0",
          "DECADQN_IMAGE_GPU": "registry.example.com/team/decadqn:0.1.0-gpu"}


def manifests() -> dict[str, dict]:
    """The manifests as `envsubst` makes them (the images are the file's only parameters)."""
    text = (KUBERAY / "rayjob.yaml").read_text()
    for name, value in IMAGES.items():
        text = text.replace("${" + name + "}", value)
    return {d["kind"]: d for d in yaml.safe_load_all(text)}


def pod_specs(job: dict):
    cluster = job["spec"]["rayClusterSpec"]
    yield "head", cluster["headGroupSpec"]
    for group in cluster["workerGroupSpecs"]:
        yield group["groupName"], group


def env_of(container: dict) -> dict:
    return {e["name"]: e for e in container.get("env", [])}


def test_rayjob_runs_a_shipped_sweep_on_the_shared_volume(tmp_path):
    docs = manifests()
    job = docs["RayJob"]
    assert job["apiVersion"] == "ray.io/v1"
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:4] == ["python", "-m", "services.cli", "sweep"]
    sweep_file = ROOT / argv[4].removeprefix(IMAGE_DIR + "/")
    assert sweep_file.exists(), argv[4]
    out = argv[argv.index("--out") + 1]
    assert len(S.plan(S.load(sweep_file, str(tmp_path / "o")), sweep_file)) == 125
    runtime_env = yaml.safe_load(job["spec"]["runtimeEnvYAML"])
    mounts = set()
    for _, group in pod_specs(job):
        for c in group["template"]["spec"]["containers"]:
            mounts |= {m["mountPath"] for m in c.get("volumeMounts", [])}
        claims = [v["persistentVolumeClaim"]["claimName"] for v in group["template"]["spec"]["volumes"]]
        assert claims == [docs["PersistentVolumeClaim"]["metadata"]["name"]]
    assert "ReadWriteMany" in docs["PersistentVolumeClaim"]["spec"]["accessModes"]
    assert any(out.startswith(m + "/") for m in mounts), (out, mounts)
    sd = runtime_env["env_vars"]["DECADQN_PROM_SD_DIR"]
    assert any(sd.startswith(m + "/") for m in mounts)
    assert runtime_env["env_vars"]["DECADQN_METRICS_HOST"] == "0.0.0.0"
    assert job["spec"]["shutdownAfterJobFinishes"] is True


def test_rayjob_groups_images_ports_and_auth():
    job = manifests()["RayJob"]
    cluster = job["spec"]["rayClusterSpec"]
    assert cluster["rayVersion"] == ray.__version__
    groups = dict(pod_specs(job))
    assert "head" in groups and len(groups) >= 3
    gpu_groups = []
    for name, group in groups.items():
        params = group["rayStartParams"]
        assert params["metrics-export-port"] == "8080", name
        (container,) = group["template"]["spec"]["containers"]
        assert container["image"] in IMAGES.values(), container["image"]
        ports = {p["containerPort"]: p["name"] for p in container["ports"]}
        assert ports.get(8080) == "metrics", name
        env = env_of(container)
        # The token comes through KubeRay's authOptions, which the operator also uses: not env.
        assert "RAY_AUTH_TOKEN" not in env and "RAY_AUTH_MODE" not in env, name
        assert env["DECADQN_METRICS_ADVERTISE_HOST"]["value"] == "$(POD_IP)"
        assert env["POD_IP"]["valueFrom"]["fieldRef"]["fieldPath"] == "status.podIP"
        limits = container["resources"]["limits"]
        if "nvidia.com/gpu" in limits:
            gpu_groups.append(name)
            assert params["num-gpus"] == str(limits["nvidia.com/gpu"])
            assert container["image"] == IMAGES["DECADQN_IMAGE_GPU"]
    assert gpu_groups == ["gpu-learners"]
    head = groups["head"]["template"]["spec"]["containers"][0]
    assert {6379, 8265, 10001, 8080} <= {p["containerPort"] for p in head["ports"]}
    assert groups["head"]["rayStartParams"]["dashboard-host"] == "0.0.0.0"
    assert cluster["authOptions"] == {"mode": "token", "secretName": "decadqn-ray-token"}
    submitter = job["spec"]["submitterPodTemplate"]["spec"]["containers"][0]
    assert env_of(submitter)["RAY_AUTH_MODE"]["value"] == "token"
    # KubeRay reads the token from the secret's key auth_token; the submitter the same key.
    assert env_of(submitter)["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"] == {
        "name": "decadqn-ray-token", "key": "auth_token"}
    # The sweep asks each run for what the GPU pods offer.
    sweep_file = ROOT / shlex.split(job["spec"]["entrypoint"])[4].removeprefix(IMAGE_DIR + "/")
    res = S.load(sweep_file, "/tmp/unused").resources
    gpu_pod = groups["gpu-learners"]["template"]["spec"]["containers"][0]["resources"]["limits"]
    assert res.num_gpus <= gpu_pod["nvidia.com/gpu"] and res.num_cpus <= float(gpu_pod["cpu"])
    monitor = manifests()["PodMonitor"]
    assert monitor["spec"]["podMetricsEndpoints"][0]["port"] == "metrics"


def test_dockerfile_matches_the_installed_ray_and_python():
    text = (KUBERAY / "Dockerfile").read_text()
    base = re.search(r"^ARG BASE=(\S+)$", text, re.M).group(1)
    py = f"py{sys.version_info.major}{sys.version_info.minor}"
    assert base == f"rayproject/ray:{ray.__version__}-{py}"
    assert f"WORKDIR {IMAGE_DIR}" in text and "-c constraints.txt" in text
    for path in ("decadqn_core", "decadqn_files", "services", "configs", "proto"):
        assert re.search(rf"^COPY .*\b{path} {path}$", text, re.M), path
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv", "runs", ".git"} <= set(ignored)


def test_ray_runtime_env_uploads_the_repo_without_venv_and_runs():
    env = yaml.safe_load((ROOT / "deploy" / "ray" / "runtime_env.yaml").read_text())
    assert env["working_dir"] == "."
    assert {".venv", "runs", ".git"} <= set(env["excludes"])
    examples = (ROOT / "deploy" / "ray" / "submit_examples.md").read_text()
    for sweep in re.findall(r"configs/sweeps/\S+\.yaml", examples):
        assert (ROOT / sweep).exists(), sweep
    assert "--runtime-env deploy/ray/runtime_env.yaml -- \\\n  decadqn" in examples  # the one way to submit


def test_images_are_parameters_not_a_local_tag():
    """Before: `image: decadqn:0.1.0`, a tag only the machine that built it has."""
    text = (KUBERAY / "rayjob.yaml").read_text()
    images = re.findall(r"^\s*image:\s*(\S+)", text, re.M)
    assert images and set(images) <= {"${DECADQN_IMAGE}", "${DECADQN_IMAGE_GPU}"}, images
    variables = set(re.findall(r"\$\{(\w+)\}", text))
    assert variables == set(IMAGES), variables  # what the documented envsubst call substitutes
    assert "envsubst '$DECADQN_IMAGE $DECADQN_IMAGE_GPU'" in text


def _pod_templates(docs):
    job = docs["RayJob"]
    yield "submitter", job["spec"]["submitterPodTemplate"]
    for name, group in pod_specs(job):
        yield name, group["template"]


def test_only_the_jobs_pods_and_prometheus_reach_the_unauthenticated_metrics():
    docs = manifests()
    policy = docs["NetworkPolicy"]
    selected = policy["spec"]["podSelector"]["matchLabels"]
    assert policy["spec"]["policyTypes"] == ["Ingress"]
    for name, template in _pod_templates(docs):
        labels = template["metadata"]["labels"]
        assert selected.items() <= labels.items(), f"{name} is not covered by the NetworkPolicy"
    peers = [rule["from"] for rule in policy["spec"]["ingress"]]
    assert [{"podSelector": {"matchLabels": selected}}] in peers  # Ray and gRPC among the job's pods
    by_peer = {r["from"][0].get("podSelector", {}).get("matchLabels", {}).get("app.kubernetes.io/name"): r
               for r in policy["spec"]["ingress"] if "namespaceSelector" in r["from"][0]}
    assert set(by_peer) == {"prometheus", "kuberay-operator"}, by_peer
    # The operator reads the job's status from the head's dashboard: that port, and only that.
    assert by_peer["kuberay-operator"]["ports"] == [{"protocol": "TCP", "port": 8265}]
    head = dict(pod_specs(docs["RayJob"]))["head"]["template"]["spec"]["containers"][0]
    assert {"containerPort": 8265, "name": "dashboard"} in head["ports"]
    assert all(r["from"] for r in policy["spec"]["ingress"]), "a rule without peers admits everyone"


def test_prometheus_reads_the_discovery_files_the_runs_write():
    """Before: the runs wrote /runs/prometheus_sd, which nothing scraped (the PodMonitor covered
    only Ray's port, the shipped prometheus.yml reads /tmp/decadqn/prometheus_sd)."""
    docs = manifests()
    runtime_env = yaml.safe_load(docs["RayJob"]["spec"]["runtimeEnvYAML"])
    sd_dir = runtime_env["env_vars"]["DECADQN_PROM_SD_DIR"]
    files = [f for c in docs["ScrapeConfig"]["spec"]["fileSDConfigs"] for f in c["files"]]
    assert f"{sd_dir}/*.json" in files
    assert docs["ScrapeConfig"]["apiVersion"] == "monitoring.coreos.com/v1alpha1"


def _check(value, type_name: str, path: str, errors: list) -> None:
    """value against a type of the kubernetes client's OpenAPI models (the Kubernetes API
    schema as the `kubernetes` package ships it): unknown fields and wrong types fail."""
    import kubernetes.client.models as km

    if type_name.startswith(("List[", "list[")):
        if not isinstance(value, list):
            errors.append(f"{path}: expected a list, got {type(value).__name__}")
            return
        for i, item in enumerate(value):
            _check(item, type_name[5:-1], f"{path}[{i}]", errors)
    elif type_name.startswith(("Dict[", "dict(")):
        if not isinstance(value, dict):
            errors.append(f"{path}: expected a mapping")
            return
        inner = type_name[5:-1].split(", ", 1)[1]
        for k, v in value.items():
            _check(v, inner, f"{path}.{k}", errors)
    elif type_name in ("str", "int", "bool", "float", "object", "datetime"):
        # The client types quantities and int-or-string fields (cpu: 2, nvidia.com/gpu: 1) as str.
        ok = {"str": (str, int, float), "int": (int,), "bool": (bool,), "float": (int, float), "object": (object,),
              "datetime": (str,)}[type_name]
        if not isinstance(value, ok) or (type_name == "int" and isinstance(value, bool)):
            errors.append(f"{path}: expected {type_name}, got {value!r}")
    else:
        model = getattr(km, type_name)
        if not isinstance(value, dict):
            errors.append(f"{path}: expected a {type_name} mapping, got {value!r}")
            return
        fields = {json_key: model.openapi_types[attr] for attr, json_key in model.attribute_map.items()}
        for key, item in value.items():
            if key not in fields:
                errors.append(f"{path}.{key}: not a field of {type_name}")
            else:
                _check(item, fields[key], f"{path}.{key}", errors)


def test_pods_and_policies_match_the_kubernetes_api_schema():
    import_or_missing("kubernetes", "installed by `make install` (the test extra, pinned in constraints.txt)")
    docs = manifests()
    errors: list[str] = []
    for name, template in _pod_templates(docs):
        _check(template, "V1PodTemplateSpec", f"RayJob {name}", errors)
    _check({k: v for k, v in docs["NetworkPolicy"].items()}, "V1NetworkPolicy", "NetworkPolicy", errors)
    _check(docs["PersistentVolumeClaim"], "V1PersistentVolumeClaim", "PersistentVolumeClaim", errors)
    assert not errors, "\n".join(errors)
    # The check itself catches what it should: a misspelt field and a wrong type.
    broken = yaml.safe_load(yaml.safe_dump(dict(_pod_templates(docs))["head"]))
    broken["spec"]["containers"][0]["imagePullPolice"] = "Always"
    broken["spec"]["containers"][0]["ports"][0]["containerPort"] = "6379"
    caught: list[str] = []
    _check(broken, "V1PodTemplateSpec", "broken", caught)
    assert len(caught) == 2, caught


CRD_SCHEMA = KUBERAY / "rayjob.schema.json"
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "integer": int, "number": (int, float)}
_INT_RANGE = {"int32": 2 ** 31, "int64": 2 ** 63}


def _check_crd(value, schema: dict, path: str, errors: list) -> None:
    """value against a CRD's structural schema as the API server applies it with strict field
    validation (`kubectl apply --validate=strict`): unknown fields, wrong types, missing required
    fields, enums, patterns, lengths and integer ranges fail. CEL rules
    (x-kubernetes-validations) are not evaluated."""
    if value is None and schema.get("nullable"):
        return
    if schema.get("x-kubernetes-int-or-string"):
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            errors.append(f"{path}: expected an int or a string, got {value!r}")
        if not isinstance(value, str):
            return  # a string goes on to the pattern below
    kind = schema.get("type")
    if kind is not None:
        wanted = _TYPES[kind]
        if not isinstance(value, wanted) or (kind in ("integer", "number") and isinstance(value, bool)):
            errors.append(f"{path}: expected {kind}, got {value!r}")
            return
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{path}: {value!r} is not one of {schema['enum']}")
    if isinstance(value, str):
        if "pattern" in schema and not re.search(schema["pattern"], value):
            errors.append(f"{path}: {value!r} does not match {schema['pattern']}")
        if len(value) > schema.get("maxLength", len(value)) or len(value) < schema.get("minLength", 0):
            errors.append(f"{path}: length {len(value)} outside the schema's bounds")
    if isinstance(value, int) and not isinstance(value, bool):
        bound = _INT_RANGE.get(schema.get("format"))
        if (bound and not -bound <= value < bound) or value < schema.get("minimum", value):
            errors.append(f"{path}: {value} out of range")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0):
            errors.append(f"{path}: fewer than {schema['minItems']} items")
        for i, item in enumerate(value):
            _check_crd(item, schema.get("items", {}), f"{path}[{i}]", errors)
    if isinstance(value, dict):
        props = schema.get("properties")
        for key in schema.get("required", []):
            if key not in value:
                errors.append(f"{path}.{key}: required")
        for key, item in value.items():
            if props is not None and key in props:
                _check_crd(item, props[key], f"{path}.{key}", errors)
            elif isinstance(schema.get("additionalProperties"), dict):
                _check_crd(item, schema["additionalProperties"], f"{path}.{key}", errors)
            elif props is not None and not schema.get("x-kubernetes-preserve-unknown-fields"):
                errors.append(f"{path}.{key}: not a field of the CRD")


def _rayjob_errors(job: dict) -> list[str]:
    crd = json.loads(CRD_SCHEMA.read_text())
    errors: list[str] = []
    if job["apiVersion"] != f"{crd['group']}/{crd['version']}" or job["kind"] != crd["kind"]:
        errors.append(f"{job['apiVersion']} {job['kind']}: not what the schema describes")
    _check_crd(job, crd["schema"], "RayJob", errors)
    return errors


def test_rayjob_matches_the_kuberay_crd_schema():
    """The RayJob's own fields (the pod templates inside it are checked above against the
    Kubernetes API) against KubeRay's CRD, as `deploy/kuberay/crd_schema.py` cut it."""
    crd = json.loads(CRD_SCHEMA.read_text())
    assert "kuberay v1.7.0" in crd["source"]
    job = manifests()["RayJob"]
    assert _rayjob_errors(job) == []
    # The templates the schema leaves to the Kubernetes models are all there are.
    assert set(crd["pod_templates"]) == {
        "spec.submitterPodTemplate", "spec.rayClusterSpec.headGroupSpec.template",
        "spec.rayClusterSpec.workerGroupSpecs[].template"}
    # The check catches what it should: a misspelt field at each level, a wrong type, a
    # missing required field and a value outside an enum.
    broken = json.loads(json.dumps(job))
    broken["spec"]["shutdownAfterJobFinish"] = True
    broken["spec"]["rayClusterSpec"]["headGroupSpec"]["rayStartParam"] = {}
    broken["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["replicas"] = "2"
    del broken["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["groupName"]
    broken["spec"]["rayClusterSpec"]["authOptions"] = {"mode": "tokens"}
    errors = _rayjob_errors(broken)
    assert len(errors) == 5, errors
    assert any("shutdownAfterJobFinish: not a field" in e for e in errors), errors
    assert any("workerGroupSpecs[0].groupName: required" in e for e in errors), errors
