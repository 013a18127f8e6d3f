"""Real-log conversion speed, scenarios per second, with ego-track conditioning off (``--smooth none``) and
on (``auto``, which smooths the jittered tracks), on 30 jittered synthetic-world tracks, on 30 tracks with
isolated 1-2 m jumps (the robust path: glitch search, gated smoothing) and, when present, the shared WOMD
scenarios (clean: ``auto`` leaves them alone, so only its plausibility check and glitch search cost)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from common import ROOT, write_result

sys.path.insert(0, str(ROOT / "tests"))
REAL = ROOT.parent / "shared" / "data" / "scenarionet-womd"


def rate(scenarios, conditioning, repeat=3) -> float:
    from redlight.data.scenarionet import convert_scenario

    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for scenario in scenarios:
            convert_scenario(scenario, "bench", conditioning=conditioning)
        best = min(best, time.perf_counter() - start)
    return len(scenarios) / best


def main() -> dict:
    from test_ego_track import world_scenario
    from test_ego_track_glitches import glitched

    from redlight.data.ego_track import TrackConditioning
    from redlight.data.scenarionet import load_scenario

    jittered = [world_scenario(i, jitter_s=0.015) for i in range(30)]
    result = {"jittered_none_per_s": round(rate(jittered, TrackConditioning(smooth="none")), 1),
              "jittered_auto_per_s": round(rate(jittered, TrackConditioning()), 1)}
    jumps = [glitched(i, "jumps") for i in range(30)]
    result.update(glitched_none_per_s=round(rate(jumps, TrackConditioning(smooth="none")), 1),
                  glitched_auto_per_s=round(rate(jumps, TrackConditioning()), 1))
    if REAL.is_dir():
        real = [load_scenario(p) for p in sorted(Path(REAL).glob("*.pkl"))]
        result.update(womd_none_per_s=round(rate(real, TrackConditioning(smooth="none")), 1),
                      womd_auto_per_s=round(rate(real, TrackConditioning()), 1))
    return write_result("convert", result)


if __name__ == "__main__":
    print(main())
