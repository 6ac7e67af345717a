"""The run's account of its inserts, per writer: what replay acknowledged to the actors
(their last reports) against what replay stored. The summary's `inserts`: acknowledged =
stored + lost, each writer counted once, whatever restarted in between."""
from __future__ import annotations

from collections.abc import Mapping


class InsertAccounts:
    def __init__(self):
        self.acked: dict[str, int] = {}
        self.resent: dict[str, int] = {}

    def note(self, status: Mapping) -> None:
        """An actor's status (services/roles/actor.py: writer_id, acked, resent)."""
        writer = status.get("writer_id")
        if not writer:
            return
        self.acked[writer] = max(self.acked.get(writer, 0), int(status.get("acked", 0)))
        self.resent[writer] = max(self.resent.get(writer, 0), int(status.get("resent", 0)))

    def summary(self, stored: Mapping[str, Mapping]) -> dict:
        """stored: replay's per-writer accounts (ReplayServer.writer_accounts of the run's
        table). A writer replay stored more for than the driver heard acknowledged (an
        actor that died between two polls) counts what was stored: nothing is lost there
        that anyone was told was kept."""
        writers = sorted(set(self.acked) | set(stored))
        rows = {}
        for w in writers:
            kept = int(stored.get(w, {}).get("sequences", 0))
            acked = max(self.acked.get(w, 0), kept)
            rows[w] = {"acknowledged": acked, "stored": kept, "lost": acked - kept,
                       "resent_requests": self.resent.get(w, 0), "gaps": int(stored.get(w, {}).get("gaps", 0))}
        total = {k: sum(r[k] for r in rows.values()) for k in ("acknowledged", "stored", "lost", "resent_requests",
                                                               "gaps")}
        return {**total, "writers": len(rows), "per_writer": rows}
