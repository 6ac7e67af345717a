"""The suite's cost summary adds up what each process recorded, and puts each compile and
each JAX-importing subprocess on the test file it was for."""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

import suite_cost_hooks as hooks


def _write(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_summary_counts_processes_and_compiles_per_test_file(tmp_path):
    a, b = "tests/services/test_a.py", "tests/core/test_b.py"
    _write(tmp_path / "1-1.jsonl", [
        {"kind": "jax_import", "pytest": True, "test": ""},
        {"kind": "backend_compile", "pytest": True, "test": b, "secs": 2.5, "fun": "jit(f)"},
        {"kind": "cache_miss", "pytest": True, "test": b},
    ])
    _write(tmp_path / "2-1.jsonl", [
        {"kind": "jax_import", "pytest": False, "test": a},
        {"kind": "ray_head", "pytest": False, "test": a},
        {"kind": "backend_compile", "pytest": False, "test": a, "secs": 4.0, "fun": "jit(g)"},
        {"kind": "backend_compile", "pytest": False, "test": a, "secs": 1.0, "fun": "jit(f)"},
        {"kind": "cache_hit", "pytest": False, "test": a},
    ])
    (tmp_path / "3-1.jsonl").write_text('{"kind": "backend_compile", "test": "x", "se')  # cut by a SIGKILL
    s = hooks.summarise(tmp_path)
    assert (s["jax_subprocesses"], s["jax_pytest"], s["ray_heads"]) == (1, 1, 1)
    assert (s["cache_hits"], s["cache_misses"], s["backend_compiles"], s["backend_compile_s"]) == (1, 1, 3, 7.5)
    assert s["slowest_programs"] == "jit(g) 1x 4 s, jit(f) 2x 4 s"
    assert s["by_file"].startswith("services/test_a.py 5 s/1, core/test_b.py 2 s/0")


def test_every_file_that_started_a_jax_subprocess_is_listed(tmp_path):
    # Twelve files that compiled longer, and one that compiled little but started a run.
    _write(tmp_path / "1-1.jsonl", [{"kind": "backend_compile", "pytest": True, "test": f"tests/test_{i}.py",
                                     "secs": 10.0 + i, "fun": "jit(f)"} for i in range(12)])
    _write(tmp_path / "2-1.jsonl", [{"kind": "jax_import", "pytest": False, "test": "tests/test_cli.py"}])
    listed = hooks.summarise(tmp_path)["by_file"].split(", ")
    assert len(listed) == 13 and listed[0] == "test_11.py 21 s/0"
    assert listed[-1] == "test_cli.py 0 s/1"


def test_a_subprocess_records_the_test_that_started_it(tmp_path):
    env = {**os.environ, "DECADQN_SUITE_COST_DIR": str(tmp_path), "PYTEST_CURRENT_TEST": "tests/x/test_y.py::t (call)",
           "PYTHONPATH": str(Path(hooks.__file__).parent)}
    subprocess.run([sys.executable, "-c", "import suite_cost_hooks as h; h._record('ray_node')"], env=env,
                   check=True, timeout=60)
    (rec,) = [json.loads(line) for p in tmp_path.glob("*.jsonl") for line in p.read_text().splitlines()]
    assert rec["test"] == "tests/x/test_y.py" and rec["kind"] == "ray_node"


def test_a_worker_of_the_shared_head_records_the_test_running_now(tmp_path):
    # Its PYTEST_CURRENT_TEST is that of the test that started the head, long gone.
    current = tmp_path / "current"
    current.write_text("tests/services/test_faults.py::test_actor_learner_and_replay_crashes")
    env = {**os.environ, "DECADQN_SUITE_COST_DIR": str(tmp_path), "DECADQN_SUITE_TEST_FILE": str(current),
           "PYTEST_CURRENT_TEST": "tests/services/test_sigterm.py::t (call)",
           "PYTHONPATH": str(Path(hooks.__file__).parent)}
    code = ("import pathlib, suite_cost_hooks as h; h._record('ray_node')\n"
            f"pathlib.Path({str(current)!r}).write_text('tests/observability/test_sweep_ray.py::t')\n"
            "h._record('jax_import')\n")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=60)
    recs = [json.loads(line) for p in tmp_path.glob("*.jsonl") for line in p.read_text().splitlines()]
    assert [r["test"] for r in recs] == ["tests/services/test_faults.py", "tests/observability/test_sweep_ray.py"]
