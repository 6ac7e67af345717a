"""The layers import downwards only: launchers (services/launch) use roles and services,
never the other way; the core knows nothing of the services; the replay and parameter
services know no algorithm."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("package, forbidden", [
    ("services/roles", "services.launch"),
    ("services/replay", "services.launch"),
    ("services/params", "services.launch"),
    ("services/rpc", "services.launch"),
    ("services/observe", "services.launch"),
    ("decadqn_core", "services"),
    ("services/replay", "decadqn_core.algorithms"),
    ("services/params", "decadqn_core.algorithms"),
])
def test_no_module_imports_upwards(package, forbidden):
    bad = {str(p.relative_to(REPO)): sorted(n for n in _imports(p) if n == forbidden or n.startswith(forbidden + "."))
           for p in sorted((REPO / package).rglob("*.py"))}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"{package} must not import {forbidden}: {bad}"


def test_the_replay_service_and_the_registry_run_without_jax():
    """What a replay role's and the registry's Ray workers import (their classes' modules and
    the replay server) loads no JAX: an import of the budget arithmetic from decadqn_core.optim
    once made every replay process pay JAX's import (3.4 s). In a fresh interpreter: pytest's
    has JAX already. (test_faults.py checks the live replay process of a run.)"""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "import services.roles.ray_roles, services.roles.replay_host, services.replay.server, "
        "services.replay.spec, services.rpc.addresses, services.observe.metrics\n"
        "print(sorted(m for m in ('jax', 'jaxlib', 'flax', 'optax', 'jaxmarl') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "[]", f"the replay role's process imports {r.stdout.strip()}"
