"""Every `--json` output of `decadqn` is exactly one JSON document on stdout; diagnostics
(jaxmarl's import-time print()s, warnings, logging) go to stderr.

The commands run as real subprocesses of the installed `decadqn` script, so that nothing
printed at import time by any library can hide from the check (in this process jaxmarl may
be imported already, and then prints nothing). Where only the document is at stake (the
counts of every adapter's preset), the CLI runs in this process under capfd, which captures
file descriptors 1 and 2 as a subprocess's pipes would; that every adapter sends jaxmarl's
chatter to stderr is then the static check below plus one subprocess.
"""
from __future__ import annotations

import ast
import importlib.util
import json
import os
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
DECADQN = str(Path(sys.executable).with_name("decadqn"))
CHATTER = "Submoduled environments"  # jaxmarl/environments/__init__.py print()s it when imported


def _jaxmarl_chatters() -> bool:
    """Whether the installed jaxmarl prints its chatter at all (read from its source, not imported)."""
    spec = importlib.util.find_spec("jaxmarl")
    init = Path(spec.origin).parent / "environments" / "__init__.py"
    return CHATTER in init.read_text()


def _run(argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    out = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return out


def one_document(stdout: str):
    """The single JSON document that is the whole of stdout, parsed strictly (no NaN/Infinity)."""

    def reject(constant):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(stdout, parse_constant=reject)


# One preset per jaxmarl-importing adapter (each imports jaxmarl first at a different place),
# and the matrix game, which does not import jaxmarl at all.
PARAMS_PRESETS = [
    ("cramped_room", True),  # OvercookedV2, the paper preset of the bug report
    ("overcooked_cramped_room", True),  # Overcooked v1
    ("configs/smoke/smax_3m.yaml", True),
    ("configs/smoke/matrix_climb.yaml", False),
]
PACKAGES = [ROOT / "decadqn_core", ROOT / "services", ROOT / "decadqn_files"]
IMPORT_JAXMARL = ROOT / "decadqn_core" / "envs" / "_jaxmarl_common.py"


def _counts(preset: str) -> dict:
    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.networks.param_table import count_params

    return count_params(C.load(presets.resolve(preset)))


@pytest.mark.subprocess  # the installed script, in a process of its own
def test_params_json_of_the_installed_script_is_one_document_and_jaxmarls_chatter_goes_to_stderr():
    out = _run([DECADQN, "params", "--env", "cramped_room", "--json"])
    doc = one_document(out.stdout)
    assert doc == _counts("cramped_room") and doc["critic"]["mixer"] == 3073
    assert CHATTER not in out.stdout
    if _jaxmarl_chatters():
        assert CHATTER in out.stderr


@pytest.mark.parametrize("preset, uses_jaxmarl", PARAMS_PRESETS)
def test_params_json_is_one_document_with_the_in_process_counts(preset, uses_jaxmarl, capfd):
    from services import cli

    capfd.readouterr()
    assert cli.main(["params", "--env", preset, "--json"]) == 0
    out = capfd.readouterr().out
    doc = one_document(out)
    assert doc == _counts(preset)
    assert doc["agent"]["total"] > 0 and CHATTER not in out


def _jaxmarl_imports(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "jaxmarl" for a in node.names):
            yield node
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "jaxmarl":
            yield node


def _misplaced_jaxmarl_imports(source: str, name: str) -> tuple[int, list[str]]:
    """(how many jaxmarl imports, those at a module's top or in a function that does not call
    import_jaxmarl() before them)."""
    tree = ast.parse(source, name)
    functions = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    imports, wrong = list(_jaxmarl_imports(tree)), []
    for imp in imports:
        owner = min((f for f in functions if f.lineno <= imp.lineno <= f.end_lineno),
                    key=lambda f: f.end_lineno - f.lineno, default=None)
        if owner is None:
            wrong.append(f"{name}:{imp.lineno}: at module level")
            continue
        calls = [c.lineno for c in ast.walk(owner) if isinstance(c, ast.Call)
                 and getattr(c.func, "id", getattr(c.func, "attr", None)) == "import_jaxmarl"]
        if not any(line < imp.lineno for line in calls):
            wrong.append(f"{name}:{imp.lineno}: in {owner.name}() without import_jaxmarl() before it")
    return len(imports), wrong


def test_every_jaxmarl_import_comes_after_import_jaxmarl_in_its_function():
    """What keeps jaxmarl's print()s off stdout wherever an adapter first imports it: no
    module imports jaxmarl at its top, and each function that does calls import_jaxmarl()
    first (decadqn_core/envs/_jaxmarl_common.py)."""
    found, wrong = 0, []
    for package in PACKAGES:
        for path in sorted(package.rglob("*.py")):
            if path != IMPORT_JAXMARL and "proto_gen" not in path.parts:
                n, bad = _misplaced_jaxmarl_imports(path.read_text(), str(path.relative_to(ROOT)))
                found, wrong = found + n, wrong + bad
    assert found >= 4  # the adapters' own imports (SMAX, Overcooked v1, ...): the walk finds them
    assert wrong == []


def test_the_jaxmarl_import_check_names_what_it_should():
    source = ("import jaxmarl\n"
              "def good():\n    import_jaxmarl()\n    from jaxmarl.environments import smax\n"
              "def late():\n    from jaxmarl import make\n    import_jaxmarl()\n"
              "def bad():\n    from jaxmarl.environments.smax import SMAX\n")
    assert _misplaced_jaxmarl_imports(source, "m.py") == (4, [
        "m.py:1: at module level", "m.py:6: in late() without import_jaxmarl() before it",
        "m.py:9: in bad() without import_jaxmarl() before it"])


CLIMB = "payoff: [[8, -12, -12], [-12, 0, 0], [-12, 0, 6]]\n"

# Dec-Tiger (Nair et al. 2003) in the MADP .dpomdp format; its horizon-2 optimum is -4.
DECTIGER = """\
agents: 2
discount: 1
values: reward
states: tiger-left tiger-right
start:
uniform
actions:
listen open-left open-right
listen open-left open-right
observations:
hear-left hear-right
hear-left hear-right
T: * :
uniform
T: listen listen :
identity
O: * :
uniform
O: listen listen : tiger-left : hear-left hear-left : 0.7225
O: listen listen : tiger-left : hear-left hear-right : 0.1275
O: listen listen : tiger-left : hear-right hear-left : 0.1275
O: listen listen : tiger-left : hear-right hear-right : 0.0225
O: listen listen : tiger-right : hear-right hear-right : 0.7225
O: listen listen : tiger-right : hear-left hear-right : 0.1275
O: listen listen : tiger-right : hear-right hear-left : 0.1275
O: listen listen : tiger-right : hear-left hear-left : 0.0225
R: listen listen: * : * : * : -2
R: open-left open-left : tiger-left : * : * : -50
R: open-right open-right : tiger-right : * : * : -50
R: open-left open-left : tiger-right : * : * : +20
R: open-right open-right : tiger-left : * : * : 20
R: open-left open-right: tiger-left : * : * : -100
R: open-left open-right: tiger-right : * : * : -100
R: open-right open-left: tiger-left : * : * : -100
R: open-right open-left: tiger-right : * : * : -100
R: open-left listen: tiger-left : * : * : -101
R: listen open-right: tiger-right : * : * : -101
R: listen open-left: tiger-left : * : * : -101
R: open-right listen: tiger-right : * : * : -101
R: listen open-right: tiger-left : * : * : 9
R: listen open-left: tiger-right : * : * : 9
R: open-right listen: tiger-left : * : * : 9
R: open-left listen: tiger-right : * : * : 9
"""


@pytest.mark.subprocess
@pytest.mark.parametrize("show_policy", [False, True])
def test_tabular_json_on_a_matrix_game(tmp_path, show_policy):
    game = tmp_path / "climb.yaml"
    game.write_text(CLIMB)
    out = _run([DECADQN, "tabular", str(game), "--restarts", "20", "--json"]
               + (["--show-policy"] if show_policy else []))
    doc = one_document(out.stdout)
    assert doc["best_value"] == 8.0 and doc["horizon"] == 1 and doc["restarts"] == 20
    assert ("best_policy" in doc) == show_policy


@pytest.mark.subprocess
def test_tabular_json_on_a_dpomdp(tmp_path):
    problem = tmp_path / "tiger.dpomdp"
    problem.write_text(DECTIGER)
    out = _run([DECADQN, "tabular", str(problem), "--horizon", "2", "--restarts", "10", "--json", "--show-policy"])
    doc = one_document(out.stdout)
    assert doc["best_value"] == pytest.approx(-4.0, abs=1e-9) and doc["certified"] is True
    assert "agent 0" in doc["best_policy"]


def _probe(load_all: bool) -> tuple[dict, str]:
    """A fresh interpreter (in this one jaxmarl may be imported already) imports jaxmarl the
    way decadqn does, with its own streams in place of sys.stdout/sys.stderr (jaxmarl's mabrax
    module resets them to sys.__stdout__/__stderr__ on the way; the helper puts the caller's
    back), then makes OvercookedV2 and asks for an environment decadqn does not adapt.
    Returns (what it found, its stderr)."""
    code = (
        "import io, json, sys\n"
        "from decadqn_core.envs._jaxmarl_common import UNUSED_ENVIRONMENTS, import_jaxmarl\n"
        "mine_out, mine_err = io.StringIO(), io.StringIO()\n"
        "sys.stdout, sys.stderr = mine_out, mine_err\n"
        "jaxmarl = import_jaxmarl()\n"
        "kept = sys.stdout is mine_out and sys.stderr is mine_err\n"
        "sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__\n"
        "sys.stderr.write(mine_err.getvalue())\n"
        "env = jaxmarl.make('overcooked_v2', layout='cramped_room')\n"
        "try:\n"
        "    jaxmarl.make('storm')\n"
        "    refused = None\n"
        "except ImportError as err:\n"
        "    refused = str(err)\n"
        "real = [n for n in UNUSED_ENVIRONMENTS if hasattr(sys.modules[f'jaxmarl.environments.{n}'], '__file__')]\n"
        "print(json.dumps({'kept': kept, 'stdout': mine_out.getvalue(), 'agents': env.num_agents,\n"
        "                  'refused': refused, 'real': real}))\n"
    )
    env = {**os.environ, "DECADQN_JAXMARL_ALL": "1" if load_all else "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    return one_document(out.stdout), out.stderr


@pytest.fixture(scope="module")
def default_probe():
    return _probe(load_all=False)


@pytest.mark.subprocess
def test_import_jaxmarl_sends_the_chatter_to_stderr_and_keeps_the_callers_streams(default_probe):
    doc, stderr = default_probe
    assert (doc["kept"], doc["stdout"], doc["agents"]) == (True, "", 2)
    if _jaxmarl_chatters():
        assert CHATTER in stderr


@pytest.mark.subprocess
@pytest.mark.parametrize("load_all", [False, True])
def test_jaxmarl_environments_decadqn_does_not_adapt_are_stand_ins_that_refuse_use(load_all, default_probe):
    """Their import is most of jaxmarl's (JAX work at module level): decadqn leaves them out
    unless asked, and a use of one says what to do instead of failing somewhere inside."""
    doc, _ = _probe(load_all=True) if load_all else default_probe
    assert doc["agents"] == 2
    if load_all:
        assert doc["refused"] is None and len(doc["real"]) == 6
    else:
        assert doc["real"] == [] and "DECADQN_JAXMARL_ALL=1" in doc["refused"], doc
