"""The run's account of its inserts, per writer: what replay acknowledged to the actors, as
the driver heard it (their last reports), against what replay stored. The summary's
`inserts`, each writer counted once, whatever restarted in between, every count exact:
acknowledged + stored_unheard = stored + lost."""
from __future__ import annotations

from collections.abc import Mapping


class InsertAccounts:
    def __init__(self):
        self.acked: dict[str, int] = {}
        self.resent: dict[str, int] = {}
        self.said_lost: dict[str, int] = {}  # durable acks a later replay start no longer held (the writer's count)

    def note(self, status: Mapping) -> None:
        """An actor's status (services/roles/actor.py: writer_id, acked, resent)."""
        writer = status.get("writer_id")
        if not writer:
            return
        self.acked[writer] = max(self.acked.get(writer, 0), int(status.get("acked", 0)))
        self.resent[writer] = max(self.resent.get(writer, 0), int(status.get("resent", 0)))
        self.said_lost[writer] = max(self.said_lost.get(writer, 0), int(status.get("lost_durable", 0)))

    def summary(self, stored: Mapping[str, Mapping]) -> dict:
        """stored: replay's per-writer accounts (ReplayServer.writer_accounts of the run's
        table). Per writer: `acknowledged`, what the driver heard; `stored`; `lost`, heard and
        not stored; `stored_unheard`, stored beyond what the driver heard (an actor that died
        between two polls: acknowledged to it, never reported). A max of the two (what this
        once reported as acknowledged) hid the second in the first: 160 heard and 320 stored
        read "320, 320, lost 0"."""
        writers = sorted(set(self.acked) | set(stored))
        rows = {}
        for w in writers:
            kept = int(stored.get(w, {}).get("sequences", 0))
            heard = self.acked.get(w, 0)
            rows[w] = {"acknowledged": heard, "stored": kept, "lost": max(0, heard - kept),
                       "stored_unheard": max(0, kept - heard), "resent_requests": self.resent.get(w, 0),
                       "gaps": int(stored.get(w, {}).get("gaps", 0)),
                       "lost_durable_said": self.said_lost.get(w, 0)}
        total = {k: sum(r[k] for r in rows.values())
                 for k in ("acknowledged", "stored", "lost", "stored_unheard", "resent_requests", "gaps",
                           "lost_durable_said")}
        return {**total, "writers": len(rows), "per_writer": rows}
