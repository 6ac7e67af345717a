"""Where the run's services listen, found through Ray instead of hard-coded.

A small named Ray actor per run (the registry) maps a role to "host:port". Servers
register when they (re)start; clients resolve before connecting and again after a
connection failed for good, so a service that Ray restarted on another port or node is
found again. A restarted server first tries its previous port, so clients that only
retry the old address reconnect too.
"""
from __future__ import annotations

import json
import os
import time
import uuid

from decadqn_files.atomic import write_atomic

REGISTRY_NAME = "decadqn-registry"
# claim()'s answer while the run is held (hold()): not spent, ask again later.
HELD = -1
# claim()'s answer to an incarnation of a role that has started again since (one alive
# behind a partition): its claims were given back and its writers fenced; it must stop.
STALE = -2


class Registry:
    """Run as a Ray actor (num_cpus=0): role -> address, and start counts per role.

    With a state_path (a file in the run directory) every change is written there and a
    registry that Ray restarts (its process or its node lost) reads it back: without it the
    restarted registry would forget the addresses, the start counts and the rollout budget
    spent, and every actor's next claim would fail."""

    _FIELDS = ("_addresses", "_starts", "_claimed", "_hold", "_held_claims", "_claimed_by", "_session")

    def __init__(self, state_path: str | None = None):
        self._addresses: dict[str, str] = {}
        self._starts: dict[str, int] = {}
        self._claimed: int | None = None
        self._hold: int | None = None
        self._held_claims = 0
        self._claimed_by: dict[str, int] = {}  # this session's claims, per actor role
        self._session = uuid.uuid4().hex[:12]  # names this session's writers (writer_prefix)
        self._path = state_path
        if state_path and os.path.exists(state_path):
            with open(state_path) as f:
                saved = json.load(f)
            for name in self._FIELDS:
                if name.lstrip("_") in saved:
                    setattr(self, name, saved[name.lstrip("_")])

    def node(self) -> str:
        """The address of the node Ray placed this registry on."""
        return node_address()

    def _save(self) -> None:
        if self._path:
            write_atomic(self._path, json.dumps({name.lstrip("_"): getattr(self, name) for name in self._FIELDS}))

    # Rollout budget: an actor claims its next rollout's sequences before running it, so
    # that all actors together run exactly the run's env steps, as the fused trainer does.
    def init_claims(self, inserted: int) -> None:
        """At the start of a session the budget spent is what replay holds (0, or its
        checkpoint on --resume). A replay that Ray restarts mid-run does not reset it:
        steps the actors took count even when a crash lost their sequences."""
        if self._claimed is None:
            self._claimed = inserted
            self._save()

    def claim(self, n: int, limit: int, role: str | None = None, incarnation: int | None = None) -> int | None:
        """Reserve n sequences; returns how many were claimed before (the global step the
        rollout starts at, in sequences), or None when the run's budget is spent. role: the
        actor claiming, so that give_back can return what its lost incarnation never stored;
        incarnation: its start number, STALE when the role has started again since (a claim
        of that one could never be stored, nor given back)."""
        if self._claimed is None:
            raise RuntimeError("claims before replay registered its contents")
        if role is not None and incarnation is not None and incarnation < self._starts.get(role, 0):
            return STALE
        if self._claimed + n > limit:
            return None
        if self._hold is not None and self._claimed + n > self._hold:
            self._held_claims += 1
            return HELD
        before, self._claimed = self._claimed, self._claimed + n
        if role is not None:
            self._claimed_by[role] = self._claimed_by.get(role, 0) + n
        self._save()
        return before

    def writer_prefix(self, role: str) -> str:
        """The id prefix of every replay writer `role` opens in this session."""
        return f"{self._session}.{role}."

    def give_back(self, role: str, stored: int) -> int:
        """`role` restarted (its process or host lost) and replay holds `stored` sequences
        from its writers of this session: the rest of what it claimed died with it, unsent
        or unacknowledged, and goes back to the budget, so the run still inserts exactly its
        total. Returns the sequences given back."""
        lost = self._claimed_by.get(role, 0) - stored
        if lost <= 0:
            return 0
        self._claimed -= lost
        self._claimed_by[role] = stored
        self._save()
        return lost

    def claimed(self) -> int:
        return self._claimed or 0

    # A hold stops the actors at a known point of the run (after `at` sequences), so that a
    # test, a dashboard demo or a debugger acts on a run that is certain to be in flight;
    # everything else (learner, evaluator, services, metrics) keeps running.
    def hold(self, at: int | None) -> None:
        """Refuse claims beyond `at` sequences (HELD) until hold(None)."""
        self._hold = at
        self._held_claims = 0
        self._save()

    def held(self) -> bool:
        """Whether an actor has been refused at the hold since it was set."""
        return self._hold is not None and self._held_claims > 0

    def set(self, role: str, address: str) -> None:
        self._addresses[role] = address
        self._save()

    def get(self, role: str) -> str | None:
        return self._addresses.get(role)

    def started(self, role: str) -> int:
        """Count one start of `role`; returns how many there were (1 on the first)."""
        self._starts[role] = self._starts.get(role, 0) + 1
        self._save()
        return self._starts[role]

    def starts(self) -> dict[str, int]:
        return dict(self._starts)


def registry(namespace: str):
    import ray

    return ray.get_actor(REGISTRY_NAME, namespace=namespace)


def resolver(namespace: str, role: str, timeout: float = 60.0):
    """A function that returns the current address of `role`, waiting up to `timeout` s
    for it to be registered."""
    import ray

    def resolve() -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                address = ray.get(registry(namespace).get.remote(role), timeout=timeout)
            except ray.exceptions.RayActorError:
                # The registry's node was lost and Ray restarts it (with its state file): ask again.
                if time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
                continue
            if address:
                return address
            if time.monotonic() > deadline:
                raise RuntimeError(f"no {role} service registered after {timeout:.0f}s")
            time.sleep(0.2)

    return resolve


def previous_port(namespace: str, role: str, host: str) -> int:
    """The port `role` had before a restart on this host (0: none, pick a free one)."""
    import ray

    address = ray.get(registry(namespace).get.remote(role))
    if not address:
        return 0
    prev_host, _, port = address.rpartition(":")
    return int(port) if prev_host.strip("[]") == host else 0


def node_address() -> str:
    """The address of the node this process runs on (where Ray placed the actor)."""
    import ray

    return ray.util.get_node_ip_address()
