"""deploy/ray and deploy/kuberay: they parse and hold what a cluster run needs."""
from __future__ import annotations

import re
import shlex
import sys

from obs_helpers import ROOT
import pytest
import ray
import yaml

from services import sweep as S

pytestmark = pytest.mark.timeout(60)
KUBERAY = ROOT / "deploy" / "kuberay"
IMAGE_DIR = "/home/ray/decadqn"  # where the Dockerfile puts the project


def manifests() -> dict[str, dict]:
    return {d["kind"]: d for d in yaml.safe_load_all((KUBERAY / "rayjob.yaml").read_text())}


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
        assert re.fullmatch(r"decadqn:\d+\.\d+\.\d+(-gpu)?", container["image"]), container["image"]
        ports = {p["containerPort"]: p["name"] for p in container["ports"]}
        assert ports.get(8080) == "metrics", name
        env = env_of(container)
        assert env["RAY_AUTH_MODE"]["value"] == "token"
        assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]["name"] == "decadqn-ray-token"
        assert env["DECADQN_METRICS_ADVERTISE_HOST"]["value"] == "$(POD_IP)"
        assert env["POD_IP"]["valueFrom"]["fieldRef"]["fieldPath"] == "status.podIP"
        limits = container["resources"]["limits"]
        if "nvidia.com/gpu" in limits:
            gpu_groups.append(name)
            assert params["num-gpus"] == str(limits["nvidia.com/gpu"])
            assert container["image"].endswith("-gpu")
    assert gpu_groups == ["gpu-learners"]
    head = groups["head"]["template"]["spec"]["containers"][0]
    assert {6379, 8265, 10001, 8080} <= {p["containerPort"] for p in head["ports"]}
    assert groups["head"]["rayStartParams"]["dashboard-host"] == "0.0.0.0"
    submitter = job["spec"]["submitterPodTemplate"]["spec"]["containers"][0]
    assert env_of(submitter)["RAY_AUTH_MODE"]["value"] == "token"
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
    for path in ("decadqn_core", "services", "configs", "proto"):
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
    assert "--runtime-env deploy/ray/runtime_env.yaml --working-dir ." in examples
