"""Read back what the W&B (offline) and TensorBoard loggers wrote, to compare with curves.jsonl.

Written independently of decadqn_core.loggers, so that a wrong tag or value there shows up
as a difference here.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
import time


def expected_scalars(row: dict) -> dict[str, float]:
    """What a curve row should become: `<kind>/<key>`, lists as `<kind>/<key>_<i>`."""
    out = {}
    for key, value in row.items():
        if key in ("kind", "env_steps") or value is None or isinstance(value, (str, bool)):
            continue
        if isinstance(value, list):
            out.update({f"{row['kind']}/{key}_{i}": v for i, v in enumerate(value) if v is not None})
        else:
            out[f"{row['kind']}/{key}"] = value
    return out


def wandb_offline_runs(root: Path, timeout: float = 30.0) -> list[dict]:
    """Every offline run under root/wandb, oldest first: its name, group, notes, config and
    history rows (W&B's own `_` keys dropped), read from the run's .wandb transaction log."""
    runs = [_wandb_run(path, timeout) for path in Path(root).glob("wandb/offline-run-*/run-*.wandb")]
    # Directory names have a one-second resolution: order by the runs' own start times.
    return sorted(runs, key=lambda r: r["start"])


def _wandb_run(path: Path, timeout: float) -> dict:
    # run.finish() returns before wandb-core (another process) has written the log's last
    # records (seen here: up to 50 ms later); the exit record is the last one.
    # A scan can also meet a record wandb-core is still writing (its checksum fails, seen once
    # in a fresh-clone run): that too is "not finished yet", read again.
    deadline = time.monotonic() + timeout
    while True:
        try:
            run = _scan(path)
        except AssertionError as err:  # wandb's datastore asserts on a partial record
            if time.monotonic() > deadline:
                raise AssertionError(f"{path}: still a partial record after {timeout:.0f} s: {err}") from err
            time.sleep(0.05)
            continue
        if run["exited"] or time.monotonic() > deadline:
            return run
        time.sleep(0.05)


def _scan(path: Path) -> dict:
    from wandb.proto import wandb_internal_pb2 as pb
    from wandb.sdk.internal import datastore

    ds = datastore.DataStore()
    ds.open_for_scan(str(path))
    run = {"dir": path.parent, "history": [], "config": {}, "exited": False, "start": 0}
    while (data := ds.scan_data()) is not None:
        rec = pb.Record()
        rec.ParseFromString(data)
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            run.update(name=rec.run.display_name, group=rec.run.run_group, notes=rec.run.notes,
                       id=rec.run.run_id, start=rec.run.start_time.ToNanoseconds())
            run["config"].update({i.key: json.loads(i.value_json) for i in rec.run.config.update})
        elif kind == "history":
            items = {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item}
            run["history"].append({k: v for k, v in items.items() if not k.startswith("_")})
        elif kind == "config":
            run["config"].update({i.key: json.loads(i.value_json) for i in rec.config.update})
        elif kind == "exit":
            run["exited"] = True
    return run


def _accumulator(logdir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "tensors": 0})
    ea.Reload()
    return ea


def tensorboard_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    ea = _accumulator(logdir)
    return {tag: [(e.step, e.value) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def tensorboard_texts(logdir: Path) -> dict[str, str]:
    from tensorboard.util import tensor_util

    ea = _accumulator(logdir)
    out = {}
    for tag in ea.Tags()["tensors"]:
        value = tensor_util.make_ndarray(ea.Tensors(tag)[-1].tensor_proto).item()
        out[tag] = value.decode() if isinstance(value, bytes) else value
    return out


def close(a: float, b: float, rel: float) -> bool:
    return math.isclose(a, b, rel_tol=rel, abs_tol=rel)


def assert_logged(run_path: Path, rows: list[dict], wandb_histories: list[list[dict]]) -> None:
    """W&B's history (all sessions, in order) and TensorBoard's scalars equal the rows."""
    history = [h for hist in wandb_histories for h in hist]
    assert len(history) == len(rows)
    for logged, row in zip(history, rows):
        want = {"env_steps": row["env_steps"], **expected_scalars(row)}
        assert set(logged) == set(want), (logged, row)
        assert all(close(logged[k], want[k], 1e-12) for k in want), (logged, row)
    scalars = tensorboard_scalars(run_path / "tensorboard")
    want_tb: dict[str, list] = {}
    for row in rows:
        for tag, v in expected_scalars(row).items():
            want_tb.setdefault(tag, []).append((row["env_steps"], v))
    assert set(scalars) == set(want_tb)
    for tag, points in want_tb.items():
        got = scalars[tag]
        assert [s for s, _ in got] == [s for s, _ in points], tag
        # TensorBoard stores scalars as float32.
        assert all(close(g, w, 1e-6) for (_, g), (_, w) in zip(got, points)), (tag, got, points)
