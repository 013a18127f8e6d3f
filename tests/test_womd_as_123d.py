"""A real WOMD scene written as a 123D log by py123d's own WOMD parser (``womd_as_123d``) reads back with
redlight's 123D reader: the ego is the ScenarioNet centre moved back 1.461 m to the rear axle, and the map keeps
every lane (py123d's map parser drops only a lane with fewer than 2 points, or shorter than its 0.25 m ray step,
and the shared scenes have only the former)."""

from pathlib import Path

import numpy as np
import pytest
from womd_as_123d import lane_feature_count, rear_axle_xy, write_womd_as_123d

from redlight.data.py123d_logs import read_log
from redlight.data.scenarionet import load_scenario

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "scenarionet-womd"


@pytest.mark.skipif(not REAL.is_dir(), reason=f"the shared WOMD scenes are not at {REAL}")
def test_a_womd_scene_written_by_py123ds_parser_reads_back(tmp_path):
    pytest.importorskip("py123d")
    # The shortest scene (fewest steps, then the smallest file): py123d's lane-boundary ray casting takes
    # most of the time, about 10 s for it.
    def length(path: Path) -> tuple[int, int]:
        return len(load_scenario(path)["metadata"]["ts"]), path.stat().st_size

    path = min(sorted(REAL.glob("*.pkl")), key=length)
    scenario = load_scenario(path)
    src = write_womd_as_123d([path], tmp_path)
    (log_dir,) = sorted(p.parent for p in src.rglob("sync.arrow"))
    assert log_dir.name == str(scenario["id"])

    content = read_log(log_dir, None, camera=None)
    assert content.dataset == "wod-motion"
    valid, rear = rear_axle_xy(scenario)
    assert len(content.pos) == valid.sum()
    np.testing.assert_allclose(content.pos, rear[valid], rtol=0, atol=1e-6)
    short = [fid for fid, f in scenario["map_features"].items()
             if str(f["type"]).startswith("LANE_") and len(f["polyline"]) < 2]
    assert len(content.lanes.polylines) == lane_feature_count(scenario) - len(short)
