"""A real multi-host Ray cluster on one Linux machine: each host is a network namespace
with its own address on a private bridge, running its own Ray node.

    sudo python deploy/netns/netns_cluster.py up --hosts 3        # prints the hosts and the job address
    sudo ip netns exec dq-h0 ray job submit --address http://10.213.7.1:8265 ...
    sudo python deploy/netns/netns_cluster.py down

Needs root (ip netns, a bridge, veth pairs). Traffic stays on the bridge: the hosts get
addresses of one /24 that no route of the machine uses, and the root namespace gets none.
Every host shares the machine's filesystem, as a cluster with a shared filesystem would.
`down` (and the test fixture, however its test ends) kills every process in the
namespaces and removes them, the veths and the bridge.
"""
from __future__ import annotations

import argparse
import ipaddress
import json
import os
from pathlib import Path
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

RAY_PORT, DASHBOARD_PORT = 6379, 8265
START_RETRIES = 2  # per host, for `ray start`'s fixed 30 s registration limit
# What `ray start` says when a node's registration with the GCS outlasted Ray's fixed limits:
# the raylet's own (30 s), or a head's client server waiting for the node's info.
SLOW_START = ("timed out during startup", "Timed out waiting for node info")
STATE = Path(os.environ.get("DECADQN_NETNS_STATE", "/run/decadqn-netns.json"))


def write_private(path: Path, text: str) -> None:
    """Write a new file only its owner can read: created exclusively (no file, and no
    symlink planted at the name, is written through) with mode 0600 from the start."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_state(path: Path, data: dict) -> None:
    """The state file (0600), replaced atomically through a fresh temporary beside it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{random.getrandbits(32):08x}")
    write_private(tmp, json.dumps(data))
    os.replace(tmp, path)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def _free_subnet() -> ipaddress.IPv4Network:
    """A /24 inside 10.200.0.0/13 that overlaps none of the machine's addresses or routes."""
    used = []
    for line in (_ip("-o", "-4", "addr").stdout + _ip("-4", "route").stdout).splitlines():
        for word in line.split():
            try:
                used.append(ipaddress.ip_network(word, strict=False))
            except ValueError:
                continue
    rng = random.Random()
    for _ in range(1000):
        net = ipaddress.ip_network(f"10.{rng.randint(200, 207)}.{rng.randint(0, 255)}.0/24")
        if not any(net.overlaps(u) for u in used if u.prefixlen > 0):
            return net
    raise RuntimeError("no free /24 in 10.200.0.0/13")


class NetnsCluster:
    poll_s = 2.0  # between the questions wait_nodes asks the head

    def __init__(self, prefix: str = "dq", hosts: int = 3, workdir: str | os.PathLike | None = None,
                 subnet: str | None = None):
        if not 2 <= hosts <= 8:
            raise ValueError("hosts: 2 to 8")
        self.prefix, self.count = prefix, hosts
        self.subnet = ipaddress.ip_network(subnet) if subnet else None
        # A private directory of its own (0700, a name nobody could have planted before),
        # unless the caller gives one. Short: Ray puts unix sockets under it.
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix=f"{prefix}-netns-", dir="/tmp"))
        self.bridge = f"{prefix}-br"
        self.procs: dict[int, subprocess.Popen] = {}
        self._node_args: dict[int, tuple] = {}
        self._retries: dict[int, int] = {}
        self._log_from: dict[int, int] = {}
        self.env: dict = dict(os.environ)  # what start_ray ran Ray with (its auth token included)
        self.logs: dict[int, Path] = {}

    # -- names ---------------------------------------------------------------------
    def ns(self, i: int) -> str:
        return f"{self.prefix}-h{i}"

    def address(self, i: int) -> str:
        return str(self.subnet.network_address + i + 1)

    @property
    def addresses(self) -> list[str]:
        return [self.address(i) for i in range(self.count)]

    @property
    def gcs(self) -> str:
        return f"{self.address(0)}:{RAY_PORT}"

    @property
    def dashboard(self) -> str:
        return f"http://{self.address(0)}:{DASHBOARD_PORT}"

    # -- network -------------------------------------------------------------------
    def create(self) -> "NetnsCluster":
        self.subnet = self.subnet or _free_subnet()
        self.workdir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.workdir.chmod(0o700)
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("link", "set", self.bridge, "up")
        for i in range(self.count):
            ns, outside, inside = self.ns(i), f"{self.prefix}-v{i}", f"{self.prefix}-p{i}"
            _ip("netns", "add", ns)
            _ip("link", "add", outside, "type", "veth", "peer", "name", inside)
            _ip("link", "set", inside, "netns", ns)
            _ip("link", "set", outside, "master", self.bridge)
            _ip("link", "set", outside, "up")
            _ip("-n", ns, "link", "set", inside, "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{self.address(i)}/{self.subnet.prefixlen}", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        return self

    def exec(self, i: int, args: list[str], **kw) -> list[str]:
        """The command line that runs args on host i."""
        return ["ip", "netns", "exec", self.ns(i), *args]

    def run(self, i: int, args: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(self.exec(i, args), capture_output=True, text=True, timeout=timeout, **kw)

    def link(self, i: int, up: bool) -> None:
        """Take host i's link down (a pulled cable: its processes live on, unreachable) or up."""
        _ip("link", "set", f"{self.prefix}-v{i}", "up" if up else "down")

    # -- Ray -----------------------------------------------------------------------
    def start_ray(self, env: dict, ray: str = "ray", cpus: list[float] | None = None,
                  resources: list[dict] | None = None, object_store_bytes: int = 100 << 20,
                  hosts: int | None = None) -> None:
        """Ray on the first `hosts` hosts (all by default; the others can join() later, as
        a replacement node does)."""
        cpus = cpus or [2] * self.count
        resources = resources or [{}] * self.count
        env = self.auth_env(env)
        # Ray's dashboard starts its modules through a multiprocessing forkserver whose
        # /tmp/pymp-* folder outlives a killed node: in the working directory, `down` removes it.
        tmp = self.workdir / "tmp"
        tmp.mkdir(mode=0o700, exist_ok=True)
        env["TMPDIR"] = str(tmp)
        self.env, self._ray, self._object_store_bytes = env, ray, object_store_bytes
        for i in range(self.count if hosts is None else hosts):
            self.join(i, cpus[i], resources[i])

    def join(self, i: int, cpus: float = 2, resources: dict | None = None) -> None:
        """Start Ray on host i (the head for i = 0, else a node joining the head's cluster)."""
        self._node_args[i] = (cpus, resources)
        self._spawn(i)
        if i == 0:
            self.wait_nodes(self._ray, 1, 300)

    def _spawn(self, i: int) -> None:
        cpus, resources = self._node_args[i]
        ray, object_store_bytes = self._ray, self._object_store_bytes
        args = [ray, "start", "--block", f"--node-ip-address={self.address(i)}", f"--num-cpus={cpus:g}",
                f"--object-store-memory={object_store_bytes}", f"--temp-dir={self.workdir / f'ray{i}'}",
                "--disable-usage-stats"]
        if resources:
            args.append(f"--resources={json.dumps(resources)}")
        if i == 0:
            args += ["--head", f"--port={RAY_PORT}", "--include-dashboard=true",
                     f"--dashboard-host={self.address(0)}", f"--dashboard-port={DASHBOARD_PORT}"]
        else:
            args.append(f"--address={self.gcs}")
        self.logs[i] = self.workdir / f"ray{i}.log"
        # Appended, so the log keeps a retried start; what this start said begins at the offset.
        self._log_from[i] = self.logs[i].stat().st_size if self.logs[i].exists() else 0
        self.procs[i] = subprocess.Popen(self.exec(i, args), env=self.env, stdout=self.logs[i].open("a"),
                                         stderr=subprocess.STDOUT, start_new_session=True, cwd=self.workdir)

    def _restart_slow_start(self, i: int) -> bool:
        """`ray start` gives a node's registration with the GCS fixed limits (30 s for the
        raylet; the head's client server waits for the node's info as long); on a loaded
        machine it can take longer, and `ray start` exits 1 (SLOW_START). Start host i once
        more, up to START_RETRIES times; any other exit is an error."""
        said = ""
        if self.logs.get(i) and self.logs[i].exists():
            with self.logs[i].open("rb") as f:
                f.seek(self._log_from.get(i, 0))
                said = f.read().decode(errors="replace")
        if not any(m in said for m in SLOW_START) or self._retries.get(i, 0) >= START_RETRIES:
            return False
        self._retries[i] = self._retries.get(i, 0) + 1
        print(f"ray start on {self.ns(i)} timed out registering (a loaded machine): starting it again "
              f"({self._retries[i]} of {START_RETRIES})", file=sys.stderr)
        self._kill_namespace(self.ns(i))
        self._spawn(i)
        return True

    def auth_env(self, env: dict) -> dict:
        """The environment of every node and client: token authentication on, with one
        token, in a file."""
        env = dict(env)
        if not env.get("RAY_AUTH_TOKEN_PATH"):
            # Token authentication on every node and client: one token (the caller's
            # RAY_AUTH_TOKEN, or made here), in a file only root reads, so that neither the
            # state file nor any process's command line carries it.
            token = self.workdir / "ray_auth_token"
            write_private(token, env.get("RAY_AUTH_TOKEN") or os.urandom(24).hex())
            env = {k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN"}
            env["RAY_AUTH_TOKEN_PATH"] = str(token)
        return {**env, "RAY_AUTH_MODE": "token"}

    def alive_nodes(self, python: str = sys.executable) -> list[str]:
        """Addresses of the nodes the GCS counts alive, asked from the head host."""
        code = ("import json, ray; ray.init(address=%r, log_to_driver=False, configure_logging=False); "
                "print('NODES', json.dumps(sorted(n['NodeManagerAddress'] for n in ray.nodes() if n['Alive'])))"
                % self.gcs)
        r = self.run(0, [python, "-c", code], timeout=120, env=self.env)
        # Ray may log to stdout after the answer (seen under load: a timestamped line last), so
        # the answer is the line that says it is.
        answer = [line[len("NODES "):] for line in r.stdout.splitlines() if line.startswith("NODES ")]
        if r.returncode != 0 or not answer:
            raise RuntimeError(f"asking the head for its nodes failed (exit {r.returncode}):\n"
                               f"{r.stdout[-2000:]}{r.stderr[-2000:]}")
        return json.loads(answer[-1])

    def wait_nodes(self, ray: str, count: int, timeout: float) -> list[str]:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            for i, p in list(self.procs.items()):
                if p.poll() is not None and not self._restart_slow_start(i):
                    raise RuntimeError(f"ray start on {self.ns(i)} exited {p.returncode}:\n{self.tail(i)}")
            try:
                last = self.alive_nodes(str(Path(ray).with_name("python")))
                if len(last) >= count:
                    return last
            except (RuntimeError, subprocess.TimeoutExpired) as err:
                last = str(err)[-300:]
            time.sleep(self.poll_s)
        raise RuntimeError(f"waited {timeout:g}s for {count} Ray nodes; last: {last}\n" +
                           "\n".join(self.tail(i) for i in self.procs))

    def tail(self, i: int, lines: int = 30) -> str:
        path = self.logs.get(i)
        text = path.read_text(errors="replace") if path and path.exists() else ""
        return f"--- ray start on {self.ns(i)} ---\n" + "\n".join(text.splitlines()[-lines:])

    def kill_host(self, i: int) -> None:
        """Host i is lost: every process in its namespace killed at once (raylet, workers, ...)."""
        self._kill_namespace(self.ns(i))

    @staticmethod
    def _kill_namespace(ns: str) -> None:
        r = _ip("netns", "pids", ns, check=False)
        for pid in r.stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass

    # -- teardown ------------------------------------------------------------------
    def destroy(self) -> None:
        for i in range(self.count):
            self._kill_namespace(self.ns(i))
        for p in self.procs.values():
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for i in range(self.count):
            _ip("netns", "del", self.ns(i), check=False)  # takes its veth end, and so the pair
            _ip("link", "del", f"{self.prefix}-v{i}", check=False)
        _ip("link", "del", self.bridge, check=False)
        shutil.rmtree(self.workdir, ignore_errors=True)

    def leftovers(self) -> list[str]:
        names = _ip("netns", "list", check=False).stdout + _ip("link", check=False).stdout
        return sorted({w.split("@")[0].rstrip(":") for w in names.split() if w.startswith(self.prefix + "-")})

    def state(self) -> dict:
        """What `down` needs, and the clients' auth settings: paths only, never the token
        itself (RAY_AUTH_TOKEN is turned into a 0600 file by auth_env)."""
        return {**self.describe(), "env": {k: v for k, v in self.env.items()
                                           if k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN_PATH")}}

    def describe(self) -> dict:
        return {"prefix": self.prefix, "hosts": self.count, "subnet": str(self.subnet),
                "ray_auth_token_path": self.env.get("RAY_AUTH_TOKEN_PATH"),
                "workdir": str(self.workdir), "namespaces": [self.ns(i) for i in range(self.count)],
                "addresses": self.addresses, "gcs": self.gcs, "dashboard": self.dashboard}


def remove_stale_clusters() -> list[str]:
    """Remove the hosts of test clusters (prefix dq<pid>) whose process is gone: a session
    killed before its teardown ran leaves them behind."""
    hosts: dict[str, int] = {}
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        prefix, _, host = (line.split() or [""])[0].rpartition("-h")
        if prefix.startswith("dq") and prefix[2:].isdigit() and host.isdigit():
            hosts[prefix] = max(hosts.get(prefix, 0), int(host) + 1)
    removed = []
    for prefix, count in sorted(hosts.items()):
        try:
            os.kill(int(prefix[2:]), 0)
            continue  # its session still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        NetnsCluster(prefix, max(2, count), workdir=f"/tmp/{prefix}").destroy()
        removed.append(prefix)
    return removed


def stable_subnet(prefix: str) -> ipaddress.IPv4Network:
    """The /24 of a prefix: the same on every `up` (a certificate made for its addresses stays
    valid), inside 10.200.0.0/13."""
    import zlib

    n = zlib.crc32(prefix.encode())
    return ipaddress.ip_network(f"10.{200 + n % 8}.{(n >> 3) % 256}.0/24")


def check_free(net: ipaddress.IPv4Network) -> None:
    for line in (_ip("-o", "-4", "addr").stdout + _ip("-4", "route").stdout).splitlines():
        for word in line.split():
            try:
                used = ipaddress.ip_network(word, strict=False)
            except ValueError:
                continue
            if used.prefixlen > 0 and net.overlaps(used):
                raise SystemExit(f"subnet {net} overlaps {used} of this machine ({line.strip()}): "
                                 "choose another with --subnet")


def make_tls(directory: Path, addresses: list[str]) -> dict:
    """A CA and a server certificate naming `addresses`, by the openssl recipe of
    docs/distributed.md: ca.pem, server.pem, server.key (0600) in `directory` (0700)."""
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    san = directory / "san.cnf"
    san.write_text("subjectAltName=" + ",".join(f"IP:{a}" for a in addresses) + "\n")
    steps = [
        ["openssl", "req", "-x509", *ec, "-days", "365", "-subj", "/CN=decadqn-ca",
         "-keyout", "ca.key", "-out", "ca.pem"],
        ["openssl", "req", *ec, "-subj", "/CN=decadqn", "-keyout", "server.key", "-out", "server.csr"],
        ["openssl", "x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
         "-days", "365", "-out", "server.pem", "-extfile", "san.cnf"],
    ]
    old = os.umask(0o077)
    try:
        for step in steps:
            r = subprocess.run(step, cwd=directory, capture_output=True, text=True, timeout=60)
            if r.returncode != 0:
                raise SystemExit(f"{' '.join(step)} failed:\n{r.stderr}")
    finally:
        os.umask(old)
    return {"ca": str(directory / "ca.pem"), "cert": str(directory / "server.pem"),
            "key": str(directory / "server.key")}


def exports(state: dict) -> list[str]:
    """The shell lines a client of the cluster needs: Ray's token and the job address."""
    env = state["env"]
    return [f"export RAY_AUTH_MODE={env['RAY_AUTH_MODE']} RAY_AUTH_TOKEN_PATH={env['RAY_AUTH_TOKEN_PATH']}",
            f"export RAY_ADDRESS={state['dashboard']}"]


HELP = f"""
The nodes run with this interpreter's directory first on their PATH ({Path(sys.executable).parent}), so a
job's `decadqn` is the one of this environment; run the tool with the environment's python.

Files: the state `down` reads is {STATE} (DECADQN_NETNS_STATE), 0600, with paths only; the working
directory (Ray's sessions, logs, the token file) is a new private one under /tmp unless --workdir
says otherwise, and `down` removes it. `env` prints the export lines for Ray's token and the job address.
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="create the hosts and start Ray on them", epilog=HELP,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    up.add_argument("--hosts", type=int, default=3)
    up.add_argument("--prefix", default="dq", help="names of the namespaces (PREFIX-h0, ...) and links")
    up.add_argument("--cpus", type=float, default=2,
                    help="logical CPUs Ray gives each node (default 2; on a small machine 1 keeps the load down)")
    up.add_argument("--subnet", help="the hosts' /24 (default: one fixed per --prefix, printed)")
    up.add_argument("--tls", metavar="DIR", help="write a CA and a server certificate for the hosts' addresses here")
    up.add_argument("--workdir", help="working directory (default: a new private one under /tmp)")
    sub.add_parser("env", help="print the export lines for Ray's token and the job address")
    sub.add_parser("down", help="kill everything on the hosts and remove them")
    args = p.parse_args(argv)
    if args.cmd == "up":
        subnet = ipaddress.ip_network(args.subnet) if args.subnet else stable_subnet(args.prefix)
        check_free(subnet)
        cluster = NetnsCluster(args.prefix, args.hosts, workdir=args.workdir, subnet=str(subnet)).create()
        ray = str(Path(sys.executable).with_name("ray"))
        env = dict(os.environ)
        env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
        try:
            cluster.start_ray(env, ray, [args.cpus] * args.hosts)
            cluster.wait_nodes(ray, args.hosts, 300)
            tls = make_tls(Path(args.tls), cluster.addresses) if args.tls else None
        except BaseException:
            cluster.destroy()
            raise
        state = {**cluster.state(), "tls": tls}
        write_state(STATE, state)
        print(f"hosts: {', '.join(f'{cluster.ns(i)} {a}' for i, a in enumerate(cluster.addresses))} "
              f"(subnet {subnet}; head {cluster.ns(0)})")
        print(f"nodes' PATH starts with {Path(sys.executable).parent}")
        if tls:
            print(f"tls: ca {tls['ca']}, certificate {tls['cert']}, key {tls['key']} "
                  f"(for {', '.join(cluster.addresses)})")
        print(f"state: {STATE}; working directory: {cluster.workdir}")
        for line in exports(state):
            print(line)
        return 0
    saved = json.loads(STATE.read_text())
    if args.cmd == "env":
        for line in exports(saved):
            print(line)
        return 0
    cluster = NetnsCluster(saved["prefix"], saved["hosts"], saved["workdir"], saved["subnet"])
    cluster.destroy()
    STATE.unlink(missing_ok=True)
    left = cluster.leftovers()
    print(f"removed {', '.join(saved['namespaces'])} and {cluster.bridge}"
          + (f"; left behind: {', '.join(left)}" if left else "; nothing left behind"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
