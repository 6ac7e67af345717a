"""Session-wide settings that must exist before any test module is imported.

Under pytest-xdist (`make test` runs two workers) this file is loaded first by the controller,
which makes the session's directories and token and puts them in the environment; the
workers it then starts inherit them, so every process of the session shares one Ray token,
one compile cache, one discovery directory and one cost record."""
import json
import os
from pathlib import Path
import shutil
import sys
import tempfile

from ci_deps import missing_dependency
import pytest
from ray_head import SHARED_HEAD_FILES, SHARED_HEAD_SCOPE, RayHead

_WORKER = os.environ.get("PYTEST_XDIST_WORKER")  # set in a worker: the controller made the session's files

_MADE: list[Path] = []  # the controller's temporary directories, removed at the session's end

if _WORKER is None:
    # Ray's token authentication (on by default in 2.60) with a token of this test session, set
    # before Ray is imported anywhere: Ray reads the mode once, and a cluster started by
    # ray.init would otherwise write ~/.ray/auth_token.
    _MADE.append(Path(tempfile.mkdtemp(prefix="decadqn-ray-token-")))
    _ray_token = _MADE[-1] / "auth_token"
    _ray_token.write_text("decadqn-tests-" + os.urandom(16).hex())
    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(_ray_token)

    # One persistent compile cache for the whole session, in the checkout (.pytest_cache/), set
    # in the environment before JAX is imported so that every process the tests start inherits
    # it: CLI runs, Ray roles (services.compile_cache "user" resolves to $DECADQN_COMPILE_CACHE)
    # and sweep tasks. Threshold 0: most of a test's compiles are small programs that the next
    # test, or the next role process, builds again. A second `make test` in the same clone
    # starts warm.
    _COMPILE_CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "decadqn-jax-cache"
    _COMPILE_CACHE.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.environ.update({
        "DECADQN_COMPILE_CACHE": str(_COMPILE_CACHE), "DECADQN_COMPILE_CACHE_MIN_SECS": "0",
        "JAX_COMPILATION_CACHE_DIR": str(_COMPILE_CACHE),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    })

    # Compile with most of XLA's optimisation off (LLVM -O0, no expensive passes): nearly all
    # of the suite's time is compiling programs that then run for a moment (measured: a tiny
    # cramped_room IQL run compiles in 17 s instead of 43 s, while SMAX 3m steps at half the
    # speed). Set in the environment, so CLI runs, Ray roles and sweep tasks inherit it. Tests
    # whose time is running, not compiling (the `learning` marker), compile at full
    # optimisation: `full_optimisation` below. JAX_DISABLE_MOST_OPTIMIZATIONS=0 in the
    # environment runs the whole suite at full optimisation.
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

    # The runs of the tests announce their exporters in a directory of this session, not in
    # the machine's /tmp/decadqn/prometheus_sd that a developer's own Prometheus may watch.
    _MADE.append(Path(tempfile.mkdtemp(prefix="decadqn-prom-sd-")))
    os.environ["DECADQN_PROM_SD_DIR"] = str(_MADE[-1])

    # What the suite cost: every process the suite starts (CLI runs, Ray roles, Ray heads)
    # loads tests/suite_cost/sitecustomize.py through PYTHONPATH and counts into this
    # session's directory; the totals are printed at the end, so a change that starts more
    # clusters or processes shows. The records go with the session's other directories at its
    # end, unless DECADQN_SUITE_COST_DIR names a directory of the caller's (then kept, to be
    # broken down further; a session that a test starts inside this one counts into this one's).
    _SUITE_COST = Path(__file__).parent / "suite_cost"
    if os.environ.get("DECADQN_SUITE_COST_DIR"):
        Path(os.environ["DECADQN_SUITE_COST_DIR"]).mkdir(parents=True, exist_ok=True)
    else:
        _MADE.append(Path(tempfile.mkdtemp(prefix="decadqn-suite-cost-")))
        os.environ["DECADQN_SUITE_COST_DIR"] = str(_MADE[-1])
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(_SUITE_COST), os.environ.get("PYTHONPATH")) if p)
    sys.path.insert(0, str(_SUITE_COST))

# This process is one of the session's pytest processes (the controller or a worker), not a
# subprocess of a test: the cost summary tells them apart by this.
os.environ["DECADQN_SUITE_PYTEST_PIDS"] = os.pathsep.join(
    p for p in (os.environ.get("DECADQN_SUITE_PYTEST_PIDS"), str(os.getpid())) if p)
import suite_cost_hooks  # noqa: E402

suite_cost_hooks.install()
_SESSION = Path(os.environ["DECADQN_SUITE_COST_DIR"])


# -- tests that need a Prometheus server ------------------------------------------------
# `make test` installs Debian's prometheus when it can. Without it, those tests (or their
# Prometheus part) do not run, and the session says so at the end, in red, with what to run:
# a green suite must not hide that its metrics were never scraped. (Recorded in a file of
# the session: the test may run in a worker, the report is the controller's.)
INSTALL_HINT = "install it with `sudo make prometheus` (Debian: `sudo apt-get install prometheus`), then rerun"


@pytest.fixture
def prometheus_server(request):
    """The prometheus binary, or None (recorded for the end-of-session NOT RUN report); under
    CI a missing one fails the test (tests/ci_deps.py)."""
    binary = shutil.which("prometheus")
    if binary is None:
        missing_dependency("a Prometheus server (no `prometheus` on PATH)", INSTALL_HINT, skip=False)
        with open(_SESSION / "not_run.jsonl", "a") as f:
            f.write(json.dumps([request.node.nodeid, "no `prometheus` on PATH"]) + "\n")
    return binary


# -- how much XLA optimises --------------------------------------------------------------
@pytest.fixture(autouse=True)
def full_optimisation(request, monkeypatch):
    """A `learning` test runs long programs: it compiles them at full optimisation, in this
    process and in the processes it starts (those that copy os.environ at the time). A module
    fixture that starts such a run sets JAX_DISABLE_MOST_OPTIMIZATIONS=0 in that run's environment itself."""
    if request.node.get_closest_marker("learning") is None:
        yield
        return
    import jax
    before = jax.config.read("jax_disable_most_optimizations")
    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


# -- what a test reports ----------------------------------------------------------------
@pytest.fixture
def report(request):
    """report(line): a line printed in the session's "reports" section at the end, also when
    the test passes (what a fault test did: which host died, what was in flight, the
    summary's counts), from whichever worker ran it."""
    def add(line: str) -> None:
        with open(_SESSION / "reports.jsonl", "a") as f:
            f.write(json.dumps([request.node.nodeid, line]) + "\n")
    return add


# -- where the tests run -----------------------------------------------------------------
# `make test` distributes whole files (`--dist loadfile`): tests that share a module-scoped
# fixture (one local run, one Ray head, one namespace cluster) run in one worker, which builds
# the fixture once. (xdist's finer `loadgroup` does not group with pytest 9.2 and xdist 3.8:
# measured, a marked group's tests ran on both workers.) The slowest files go first, so that
# no worker is left running one of them after the other is done.
SLOWEST_FIRST = [
    "services/test_local_e2e.py", "services/test_faults.py", "services/test_multihost.py",
    "services/test_cluster_chaos.py", "observability/test_sweep_ray.py", "replay/test_replay_chaos.py",
    "core/test_all_algorithms.py", "core/test_fused_learning.py",
    "services/test_learner_equivalence.py", "test_wheel.py", "services/test_cluster_mode.py",
]


# Each of these starts a cluster of Ray nodes in network namespaces and a cluster run on it:
# one worker runs them one after another. Side by side (ci11, ci12) every Ray test of both
# workers ran up to 1.8x slower (docs/testing.md).
NETNS_CLUSTER_FILES = frozenset({"tests/services/test_multihost.py", "tests/services/test_cluster_chaos.py"})


def _file_rank(path: str) -> int:
    return next((i for i, p in enumerate(SLOWEST_FIRST) if path.endswith(p)), len(SLOWEST_FIRST))


def _rank(item) -> int:
    path = item.nodeid.split("::")[0]
    if path in SHARED_HEAD_FILES:  # together, so that the head can stop after the last of them
        return min(_file_rank(p) for p in SHARED_HEAD_FILES)
    return _file_rank(path)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_rank)  # stable: within a rank, the collection order
    strays = sorted({i.nodeid.split("::")[0] for i in items if "shared_ray_head" in getattr(i, "fixturenames", ())}
                    - SHARED_HEAD_FILES)
    if strays:
        raise pytest.UsageError(f"{', '.join(strays)} use(s) the shared_ray_head fixture: add the file to tests/"
                                "ray_head.py's SHARED_HEAD_FILES, so that it runs on the worker that has the head")


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: absent without xdist
def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile`, with SHARED_HEAD_FILES as one scope: the files that share the
    session's Ray head run on one worker, one after another, so that the session starts one
    head and no fault test's kills meet a sweep's run. Any other --dist: xdist's own."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SharedHeadScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            scope = super()._split_scope(nodeid)
            if scope in NETNS_CLUSTER_FILES:
                return "netns-clusters"
            return SHARED_HEAD_SCOPE if scope in SHARED_HEAD_FILES else scope

    return SharedHeadScheduling(config, log)


@pytest.fixture(scope="session")
def shared_ray_head():
    """The session's Ray cluster for the tests that only need one (tests/ray_head.py), with
    the session's token, so that a test's own process joins it with
    ray.init(address=shared_ray_head.gcs_address)."""
    current = _SESSION / f"shared-head-test-{os.getpid()}"
    current.write_text("")
    head = RayHead(num_cpus=2, token=Path(os.environ["RAY_AUTH_TOKEN_PATH"]),
                   env={"DECADQN_SUITE_TEST_FILE": str(current)})
    head.current_test = current
    _SHARED_HEAD["head"] = head
    yield head
    head.stop()


_SHARED_HEAD: dict = {}  # the session's shared head once started, for the hook below


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item, nextitem):
    """The shared head stops once the last of its files' tests is done, not at the end of
    the session: idle, its dashboard and agents took ~5 CPU-seconds a minute from the tests
    still running. (xdist holds a worker's last test back until it knows what comes next.)"""
    result = yield
    head = _SHARED_HEAD.get("head")
    in_scope = lambda it: it is not None and it.nodeid.split("::")[0] in SHARED_HEAD_FILES
    if head is not None and in_scope(item) and not in_scope(nextitem):
        head.stop()
    return result


@pytest.fixture(autouse=True)
def _shared_head_counts_for_the_test(request):
    """The shared head's workers outlive each test: what they cost goes on the test that is
    running now (tests/suite_cost/suite_cost_hooks.py reads the file)."""
    if "shared_ray_head" in request.fixturenames:
        head = request.getfixturevalue("shared_ray_head")
        if head.proc.poll() is not None:
            pytest.fail("the shared Ray head was stopped after the last test of SHARED_HEAD_FILES, and this one "
                        "asks for it: its tests must run one after another (tests/conftest.py, _rank)")
        head.current_test.write_text(request.node.nodeid)
    yield


def pytest_unconfigure(config):
    for made in _MADE:  # after the summary, which reads the cost records
        shutil.rmtree(made, ignore_errors=True)


def pytest_terminal_summary(terminalreporter):
    if _WORKER is not None:
        return
    tr = terminalreporter
    cost = suite_cost_hooks.summarise(_SESSION)
    tr.section("suite cost", sep="-")
    tr.line("ray clusters started {ray_heads} (other ray nodes {ray_nodes}); processes importing jax: "
            "{jax_subprocesses} subprocesses + {jax_pytest} pytest processes; compile cache hits {cache_hits}, "
            "misses {cache_misses}; XLA compile requests {backend_compiles} ({backend_compile_s} s)".format(**cost))
    tr.line("compile time by program: {slowest_programs}".format(**cost))
    tr.line("compile time / JAX-importing subprocesses by test file: {by_file}".format(**cost))
    reports_file = _SESSION / "reports.jsonl"
    if reports_file.exists():
        tr.section("reports", sep="-")
        for nodeid, line in (json.loads(x) for x in reports_file.read_text().splitlines()):
            tr.line(f"{nodeid.rsplit('::', 1)[-1]}: {line}")
    not_run_file = _SESSION / "not_run.jsonl"
    not_run = [json.loads(line) for line in not_run_file.read_text().splitlines()] if not_run_file.exists() else []
    if not not_run:
        return
    tr.section(f"NOT RUN: {len(not_run)} test(s) need a Prometheus server", sep="!", red=True, bold=True)
    for nodeid, why in not_run:
        tr.line(f"{nodeid}: {why}", red=True)
    tr.line(INSTALL_HINT, red=True)
