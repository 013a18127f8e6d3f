"""The closed loop's lateral modes, the run-folder subfolder each writes, and the request a result answers
(no heavy dependencies: the sweep runner and the report read it without importing the simulator)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

MODE_FOLDERS = {"policy": "closed_loop", "lane": "closed_loop_lane"}
"""``--lateral`` mode -> its output folder in a run folder. ``policy``: the tracker follows the plan's path and
speed (full closed loop); ``lane``: it keeps the lane and the policy sets only the speed."""


@dataclass(frozen=True)
class DriveRequest:
    """What to drive and how: the split's first ``scenarios`` sequences (or exactly ``ids``), in each of the
    ``lateral`` modes, with the loop's settings. Recorded in each ``closed_loop.json`` as ``request``, so a
    rerun can tell whether a result answers the same request (``result_matches``)."""

    split: str = "test"
    scenarios: int | None = None
    ids: tuple[str, ...] | None = None
    lateral: tuple[str, ...] = ("policy",)
    replan_s: float = 0.5
    batch_size: int = 64
    resamples: int = 1000

    def record(self) -> dict:
        """The fields that decide which drives a result holds (the request a result answers)."""
        return {"split": self.split, "scenarios": self.scenarios, "ids": list(self.ids) if self.ids else None,
                "replan_s": self.replan_s}


SCORING_VERSION = 2
"""The closed-loop metrics' definition a ``closed_loop.json`` was scored with (its ``scoring`` key; absent: 1).
2: a red that no drive can stop for from the logged state it starts in is not scored
(``metrics.DriveTrace.too_late_at_start``); 1 counted it, against every policy alike."""


def result_matches(path: Path, request: dict) -> bool:
    """Whether the ``closed_loop.json`` at ``path`` exists, answers ``request`` (``DriveRequest.record``) and was
    scored with ``SCORING_VERSION``: a rerun with another ``--scenarios N`` or split must drive again, not keep
    the old result, and so must one scored under an older definition (drives are deterministic, so only the
    scores change)."""
    if not path.is_file():
        return False
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return stored.get("request") == request and stored.get("scoring", 1) == SCORING_VERSION


def missing_modes(folder: str | Path, request: DriveRequest) -> list[str]:
    """The modes of ``request.lateral`` whose result in run folder ``folder`` is absent or answers another
    request."""
    record = request.record()
    return [mode for mode in dict.fromkeys(request.lateral)
            if not result_matches(Path(folder) / MODE_FOLDERS[mode] / "closed_loop.json", record)]
