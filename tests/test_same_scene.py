"""Same scene, same sample: the shared WOMD scenes through both real-log adapters, frame by frame.

One side is ``convert-scenarionet`` on the ScenarioNet pickles. The other is ``convert-123d`` on 123D logs that
py123d's own WOMD parser and writers made of the same scenes (``womd_as_123d``). So the test cannot pass on a
convention both sides of our own code share, as the py123d round trip (our exporter, our reader) could.

Before the contract named one ego point and one perception window, the two gave on these 948 frames: stop-line
presence agreeing on 31%, the light on 84%, futures 0.40 m and histories 0.13 m/s apart, routes up to 109 m.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from redlight.data.py123d_logs import convert_directory as convert_123d
from redlight.data.py123d_logs import convert_log, read_log
from redlight.data.scenarionet import convert_directory as convert_pickles
from redlight.data.scenarionet import convert_scenario, load_scenario
from redlight.data.shards import read_manifest

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenarionet-womd"
pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"the shared WOMD scenes are not at {REAL}")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The shared scenes as 123D logs written by py123d's WOMD parser (about 90 s: its lane-boundary search)."""
    pytest.importorskip("py123d")
    from womd_as_123d import write_womd_as_123d

    return write_womd_as_123d(sorted(REAL.glob("*.pkl")), tmp_path_factory.mktemp("womd123d"))


def _by_t0(samples: list[dict]) -> dict[int, dict]:
    return {int(s["sample_id"].rsplit("-t", 1)[1]): s for s in samples}


def test_every_frame_agrees_through_both_adapters(logs):
    folders = {p.parent.name: p.parent for p in logs.rglob("sync.arrow")}
    frames, disagreements = 0, []
    worst = dict.fromkeys(("history", "future", "route", "v0", "rho"), 0.0)
    agree = dict.fromkeys(("stop_line_present", "tl_state", "tl_amber"), 0)
    for path in sorted(REAL.glob("*.pkl")):
        scenario = load_scenario(path)
        pickles = _by_t0(convert_scenario(scenario, path.name, frame_stride=1))
        logged = _by_t0(convert_log(read_log(folders[str(scenario["id"])], None, camera=None), frame_stride=1,
                                    image_size=None).samples)
        assert set(pickles) == set(logged), (path.name, sorted(set(pickles) ^ set(logged)))
        for t0, a in pickles.items():
            b = logged[t0]
            frames += 1
            both = a["future_mask"] & b["future_mask"]
            assert (a["future_mask"] == b["future_mask"]).all(), (path.name, t0)
            gaps = {"history": np.abs(a["ego_history"][:, :2] - b["ego_history"][:, :2]).max(),
                    "future": np.abs(np.cumsum(a["future_delta"], 0) - np.cumsum(b["future_delta"], 0))[both]
                    .max(initial=0), "route": np.abs(a["route"] - b["route"]).max(),
                    "v0": abs(float(a["v0"]) - float(b["v0"]))}
            for key, gap in gaps.items():
                worst[key] = max(worst[key], float(gap))
            if a["stop_line_present"] and b["stop_line_present"]:
                worst["rho"] = max(worst["rho"], abs(float(a["stop_line_rho"]) - float(b["stop_line_rho"])))
            for key in agree:
                same = int(a[key]) == int(b[key])
                agree[key] += same
                if not same:
                    disagreements.append(f"{path.name} t0={t0} {key}: scenarionet {a[key]} 123d {b[key]}")
    print(f"{frames} frames; worst: {worst}; agreeing: {agree}", *disagreements, sep="\n")
    assert frames > 900
    assert worst["history"] <= 0.05 and worst["future"] <= 0.05 and worst["route"] <= 0.05, worst
    assert worst["v0"] <= 0.05 and worst["rho"] <= 0.1, worst
    assert all(n >= 0.99 * frames for n in agree.values()), (agree, disagreements)


def test_both_manifests_record_the_same_ego_point_and_window(logs, tmp_path):
    convert_pickles(REAL, tmp_path / "pickles")
    convert_123d(logs, tmp_path / "logs", camera=None)
    mine, theirs = (read_manifest(tmp_path / name)["generator"] for name in ("pickles", "logs"))
    assert mine["ego_reference"]["point"] == theirs["ego_reference"]["point"] == "rear_axle"
    assert mine["perception_window"] == theirs["perception_window"]
    # ScenarioNet's box centres moved by py123d's parameter for WOMD's vehicle; py123d's logs report the same.
    assert mine["ego_reference"]["rear_axle_behind_centre_m"] == {"waymo": 1.461}
    assert theirs["ego_reference"]["rear_axle_behind_centre_m"] == {"wod-motion": pytest.approx(1.461)}
    json.dumps([mine, theirs])
