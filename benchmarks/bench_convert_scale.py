"""Conversion at a fleet's scale (``convert-123d``, ``convert-scenarionet``), ratios in one run:

- **city**: the per-frame cost of ``convert-123d`` (camera-less, every step a frame) on 10 world logs that share
  one city map of 200, 2,000 and 20,000 lanes (``city_logs.py``: the logs' own roads on tiles of their own,
  filler streets for the rest; the same logs each time). Reported end to end (wall / frames, the map built once
  for the 10 logs) and without the once-per-map build (the stages a frame pays). With ``--baseline DIR`` (a
  checkout of an earlier redlight, e.g. ``git worktree add /tmp/before <commit>``) the same conversions run with
  that code too, in a subprocess each, so "today's" cost is measured on the same machine in the same run.
- **logs/s**: world logs with their camera (64x128, JPEG) through ``convert-123d`` in 1 process, 2 local
  workers and a local Ray of 2 CPUs, on 40 and on 120 logs: the end-to-end rate on 120 (start-up included) and
  the marginal rate between the two sizes (the steady state once the workers run) with the start-up it
  implies; the same for ``convert-scenarionet`` on 70 and 210 copies of the shared WOMD scenes (renamed), when
  ../shared/data is present.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, write_result

SHARED = ROOT.parent / "shared" / "data" / "scenarionet-womd"
CONVERT = """
import json, sys, time
from redlight.data.py123d_logs import convert_directory
t = time.perf_counter()
kwargs = {} if sys.argv[3] == "baseline" else {"progress": False}
s = convert_directory(sys.argv[1], sys.argv[2], camera=None, frame_stride=1, **kwargs)
print(json.dumps({"seconds": time.perf_counter() - t, "frames": sum(s["frames"].values()),
                  "timings": s.get("timings")}))
"""


def _convert_in(tree: Path, src: Path, out: Path, label: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-c", CONVERT, str(src), str(out), label], capture_output=True, text=True,
                          env=env, cwd=str(tree), timeout=3600)
    if done.returncode:
        raise RuntimeError(f"{label} conversion failed: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def city(baseline: Path | None, logs: int = 10) -> dict:
    from city_logs import write_city

    out = {"logs": logs, "how": "world logs on tiles of one shared 123D city map, filler streets for the rest"}
    with tempfile.TemporaryDirectory() as tmp:
        for lanes in (200, 2000, 20000):
            src = write_city(Path(tmp) / f"city{lanes}", lanes, logs)
            row = {}
            for label, tree in (("now", ROOT), ("baseline", baseline)):
                if tree is None:
                    continue
                got = _convert_in(tree, src, Path(tmp) / f"out-{label}-{lanes}", label)
                row[f"{label}_ms_per_frame"] = round(1000 * got["seconds"] / got["frames"], 3)
                if got["timings"]:
                    share = got["timings"]["stage_share"]
                    row[f"{label}_ms_per_frame_without_map_build"] = round(
                        1000 * got["seconds"] * (1 - share.get("map", 0.0)) / got["frames"], 3)
                    row[f"{label}_map_build_s"] = round(got["seconds"] * share.get("map", 0.0), 2)
                row["frames"] = got["frames"]
            out[f"lanes_{lanes}"] = row
    now = [out[f"lanes_{n}"]["now_ms_per_frame_without_map_build"] for n in (200, 20000)]
    out["now_20000_over_200_without_map_build"] = round(now[1] / now[0], 2)
    out["now_20000_over_200_end_to_end"] = round(out["lanes_20000"]["now_ms_per_frame"]
                                                 / out["lanes_200"]["now_ms_per_frame"], 2)
    if baseline is not None:
        out["baseline_20000_over_200"] = round(out["lanes_20000"]["baseline_ms_per_frame"]
                                               / out["lanes_200"]["baseline_ms_per_frame"], 2)
        out["now_over_baseline_at_200"] = round(out["lanes_200"]["now_ms_per_frame"]
                                                / out["lanes_200"]["baseline_ms_per_frame"], 2)
    return out


def _rates(convert, small: tuple[Path, int], big: tuple[Path, int], tmp: Path) -> dict:
    """Each mode on two job sizes: the end-to-end rate on the larger, and the marginal rate between the two (the
    logs added over the time they added) with the fixed start-up it implies (workers' and Ray's start)."""
    row = {}
    for label, kwargs in (("one_process", {}), ("two_workers", {"workers": 2}),
                          ("ray_two_cpus", {"workers": 2, "ray": "local"})):
        seconds = []
        for src, _ in (small, big):
            t = time.perf_counter()
            convert(src, tmp / f"{label}-{src.name}", progress=False, **kwargs)
            seconds.append(time.perf_counter() - t)
        marginal = (big[1] - small[1]) / (seconds[1] - seconds[0])
        row[label] = {"logs_per_s": round(big[1] / seconds[1], 3), "marginal_logs_per_s": round(marginal, 3),
                      "start_up_s": round(seconds[1] - big[1] / marginal, 2)}
    for label in ("two_workers", "ray_two_cpus"):
        row[f"{label}_over_one"] = round(row[label]["logs_per_s"] / row["one_process"]["logs_per_s"], 2)
        row[f"{label}_over_one_marginal"] = round(row[label]["marginal_logs_per_s"]
                                                  / row["one_process"]["marginal_logs_per_s"], 2)
    return row


def throughput(small: int = 40, big: int = 120) -> dict:
    import shutil

    from redlight.data.codecs import FrameCodec
    from redlight.data.py123d_logs import convert_directory
    from redlight.data.scenarionet import convert_directory as convert_pickles
    from redlight.data.scenarionet import load_scenario
    from redlight.data.synthetic.export_123d import export_world
    from redlight.data.synthetic.world import WorldConfig

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        logs = export_world(tmp / "logs-big", big, seed=0, config=WorldConfig())
        out["export_logs_per_s"] = round(big / (time.perf_counter() - t), 3)
        for log in logs[:small]:
            shutil.copytree(log, tmp / "logs-small" / log.relative_to(tmp / "logs-big"))

        def camera(src, dst, **kwargs):
            return convert_directory(src, dst, image_size=(64, 128), codec=FrameCodec("jpeg"), **kwargs)

        out["convert_123d"] = {"logs": [small, big], **_rates(camera, (tmp / "logs-small", small),
                                                              (tmp / "logs-big", big), tmp / "123d")}
        if SHARED.is_dir():
            scenes = sorted(SHARED.glob("*.pkl"))
            sizes = {}
            for name, copies in (("womd-small", 10), ("womd-big", 30)):
                src = tmp / name
                src.mkdir()
                for copy in range(copies):
                    for path in scenes:
                        scenario = load_scenario(path)
                        scenario["id"] = f"{scenario['id']}-copy{copy}"
                        (src / f"{path.stem}-copy{copy}.pkl").write_bytes(pickle.dumps(scenario))
                sizes[name] = (src, copies * len(scenes))
            out["convert_scenarionet"] = {"logs": [sizes["womd-small"][1], sizes["womd-big"][1]],
                                          **_rates(convert_pickles, sizes["womd-small"], sizes["womd-big"],
                                                   tmp / "sn")}
    return out


def main(baseline: str | None = None) -> dict:
    baseline = baseline or os.environ.get("REDLIGHT_BASELINE_TREE")
    return write_result("convert_scale", {"city": city(Path(baseline) if baseline else None),
                                          "throughput": throughput(), "cpus": os.cpu_count()})


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", default=None, help="a checkout of an earlier redlight to measure beside")
    print(json.dumps(main(parser.parse_args().baseline), indent=2))
