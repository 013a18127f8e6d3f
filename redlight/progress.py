"""Where a run's process is, for whoever watches it: the stage (data, fit, test, closed loop, DAgger), how far it is
(done of total, in its unit) and when each stage started and ended.

A process started by ``redlight sweep`` finds ``REDLIGHT_PROGRESS_FILE`` in its environment and writes that JSON
file, atomically and at most once a second; the sweep reads it for its progress display and records the stages'
times in the run's ``run.json``. Without the variable every call is a no-op, so a plain ``redlight fit`` is
unchanged.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

PROGRESS_ENV = "REDLIGHT_PROGRESS_FILE"
MIN_INTERVAL_S = 1.0

_state: dict = {"stages": {}, "current": None, "written": 0.0}


def _path() -> Path | None:
    path = os.environ.get(PROGRESS_ENV)
    return Path(path) if path else None


def report(stage: str, done: int, total: int | None, unit: str, force: bool = False) -> None:
    """Record that ``stage`` has done ``done`` of ``total`` ``unit`` (steps, sequences, scenarios, rounds).
    The first report of a stage starts it (and ends the stage before); ``finish`` ends the last. A stage entered
    again (DAgger's drives, one a round) adds its new interval to ``seconds``; ``first`` is the count its first
    report gave (a resumed fit's restored step), so a rate is (done - first) / seconds."""
    path = _path()
    if path is None:
        return
    now = time.time()
    stages = _state["stages"]
    current = _state["current"]
    if current != stage:
        if current is not None:
            _close(stages[current], now)
        record = stages.setdefault(stage, {"start": now, "seconds": 0.0, "first": int(done)})
        record.pop("end", None)
        record["since"] = now
        _state["current"] = stage
        force = True
    stages[stage].update({"done": int(done), "total": None if total is None else int(total), "unit": unit})
    if force or done == total or now - _state["written"] >= MIN_INTERVAL_S:
        _write(path, now)


def _close(record: dict, now: float) -> None:
    if "end" not in record:
        record["seconds"] = record.get("seconds", 0.0) + now - record.get("since", record["start"])
        record["end"] = now


def seconds(record: dict, now: float | None = None) -> float:
    """A stage record's time so far (its closed intervals, and the open one up to ``now``)."""
    if "end" in record:
        return float(record.get("seconds", record["end"] - record["start"]))
    now = time.time() if now is None else now
    return float(record.get("seconds", 0.0) + now - record.get("since", record["start"]))


def finish(stage: str) -> None:
    """End ``stage`` (its last report stands)."""
    path = _path()
    if path is None or stage not in _state["stages"]:
        return
    _close(_state["stages"][stage], time.time())
    if _state["current"] == stage:
        _state["current"] = None
    _write(path, time.time())


def _write(path: Path, now: float) -> None:
    from redlight.atomic import atomic_write_json

    _state["written"] = now
    atomic_write_json(path, {"pid": os.getpid(), "time": now, "current": _state["current"],
                             "stages": _state["stages"]})


def read(path: str | Path) -> dict | None:
    """A progress file's content, or None while there is none (or it is being replaced)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
