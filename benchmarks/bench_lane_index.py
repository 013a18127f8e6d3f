"""The ego's lane lookup (``Lanes.locate``, once per converted frame) on maps of 200, 2,000 and 20,000 lanes:
the grid index against the scan over every lane it replaced, both answering the same lanes (checked here).

The city is the shared WOMD scenes' lanes tiled side by side (1 km apart) until it holds the lane count, or,
without ../shared/data, random lanes at the same density; the queries are points near its lanes."""

from __future__ import annotations

import glob
import math
import pickle
import time

import numpy as np
from common import ROOT, write_result

SHARED = ROOT.parent / "shared" / "data" / "scenarionet-womd"


def womd_lanes() -> list[np.ndarray]:
    from redlight.data.lane_graph import Lanes

    out = []
    for path in sorted(glob.glob(str(SHARED / "*.pkl"))):
        with open(path, "rb") as fh:
            out += list(Lanes.from_scenarionet(pickle.load(fh)["map_features"]).polylines.values())
    return out


def tiled_city(n: int, base: list[np.ndarray], rng) -> dict[str, np.ndarray]:
    if not base:  # random lanes, about 40 m long
        base = [rng.uniform(-300, 300, 2) + np.cumsum(rng.uniform(1, 4, (12, 2)), axis=0) for _ in range(400)]
    lanes, tile = {}, 0
    while len(lanes) < n:
        offset = 1000.0 * np.array([tile % 20, tile // 20])
        for k, poly in enumerate(base):
            if len(lanes) == n:
                break
            lanes[f"t{tile}-{k}"] = poly + offset
        tile += 1
    return lanes


def main(queries: int = 300) -> dict:
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from test_lane_graph import scan

    from redlight.data.lane_graph import Lanes

    rng = np.random.default_rng(0)
    base, out = womd_lanes(), {"city": "tiled WOMD lanes" if SHARED.is_dir() else "random lanes"}
    for n in (200, 2000, 20000):
        lanes = Lanes(tiled_city(n, base, rng), {})
        first_tile = [p for k, p in lanes.polylines.items() if k.startswith("t0-")]
        points = np.concatenate(first_tile)
        qs = [(points[rng.integers(len(points))] + rng.normal(0, 1.5, 2), rng.uniform(-math.pi, math.pi))
              for _ in range(queries)]
        t = time.perf_counter()
        lanes.locate(*qs[0])  # builds the index
        build = time.perf_counter() - t
        t = time.perf_counter()
        got = [lanes.locate(xy, h) for xy, h in qs]
        indexed = (time.perf_counter() - t) / queries
        t = time.perf_counter()
        want = [scan(lanes, xy, h) for xy, h in qs]
        scanned = (time.perf_counter() - t) / queries
        assert got == want
        out[f"lanes_{n}"] = {"index_us": round(1e6 * indexed, 1), "scan_us": round(1e6 * scanned, 1),
                             "index_build_s": round(build, 3)}
    out["index_20000_over_200"] = round(out["lanes_20000"]["index_us"] / out["lanes_200"]["index_us"], 2)
    out["scan_20000_over_200"] = round(out["lanes_20000"]["scan_us"] / out["lanes_200"]["scan_us"], 2)
    return write_result("lane_index", out)


if __name__ == "__main__":
    main()
