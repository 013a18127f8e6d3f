"""The conversion engine: one process, two local workers and a local Ray of 2 CPUs write the same bytes; a run
with a failing log names it, commits the rest and resumes to the dataset an uninterrupted run writes."""

import hashlib
import json
import pickle
from pathlib import Path

import pytest
from test_ego_track import world_scenario

from redlight.data.codecs import FrameCodec
from redlight.data.conversion import FAILURES, PARTS_DIR, LogJob
from redlight.data.scenarionet import ScenarioError
from redlight.data.scenarionet import convert_directory as convert_pickles


def digest(root: Path) -> dict[str, str]:
    """Every file of a dataset by its SHA-256 (the manifest's too: it holds no time or path of the run's own)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def pickles(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("scenarios")
    for i in range(8):
        (src / f"s{i}.pkl").write_bytes(pickle.dumps(world_scenario(i)))
    return src


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """Four world sequences as 123D logs with their camera (py123d's writers)."""
    pytest.importorskip("py123d")
    from redlight.data.synthetic.export_123d import export_world
    from redlight.data.synthetic.world import WorldConfig

    src = tmp_path_factory.mktemp("logs")
    export_world(src, 4, seed=2, config=WorldConfig(image_height=32, image_width=64))
    return src


def test_one_process_workers_and_ray_write_the_same_bytes(logs, tmp_path):
    from redlight.data.py123d_logs import convert_directory

    kwargs = {"image_size": (32, 64), "frame_stride": 5, "codec": FrameCodec("jpeg"), "val_fraction": 0.25,
              "test_fraction": 0.25}
    one = convert_directory(logs, tmp_path / "one", **kwargs)
    two = convert_directory(logs, tmp_path / "two", workers=2, **kwargs)
    ray = convert_directory(logs, tmp_path / "ray", workers=2, ray="local", **kwargs)
    assert one["frames"] == two["frames"] == ray["frames"] and sum(one["frames"].values()) > 40
    assert digest(tmp_path / "one") == digest(tmp_path / "two") == digest(tmp_path / "ray")
    assert not (tmp_path / "one" / PARTS_DIR).exists()  # the parts are gone once the manifest is written
    timings = one["timings"]
    assert {"read", "map", "track", "camera", "frames", "write"} <= set(timings["stage_share"])
    assert abs(sum(timings["stage_share"].values()) - 1.0) < 1e-3 and len(timings["slowest_logs"]) == 4


def test_scenarionet_files_convert_the_same_in_two_workers(pickles, tmp_path):
    one = convert_pickles(pickles, tmp_path / "one", rear_axle_offset=0.0)
    two = convert_pickles(pickles, tmp_path / "two", rear_axle_offset=0.0, workers=2)
    assert one["frames"] == two["frames"] and digest(tmp_path / "one") == digest(tmp_path / "two")


def test_a_failing_log_is_named_and_the_rerun_converts_only_the_rest(pickles, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for path in sorted(pickles.glob("*.pkl")):
        (src / path.name).write_bytes(path.read_bytes())
    good = (src / "s5.pkl").read_bytes()
    (src / "s5.pkl").write_bytes(b"truncated in transfer")
    out = tmp_path / "out"
    with pytest.raises(ScenarioError, match=r"1 of 8 logs failed; the first: .*s5\.pkl: ScenarioError: .*not a "
                                            r"readable pickle.*failures\.json.*keeps the 7 done"):
        convert_pickles(src, out, rear_axle_offset=0.0, workers=2)
    failures = json.loads((out / PARTS_DIR / FAILURES).read_text())
    assert [f["log"] for f in failures] == ["s5.pkl"] and "not a readable pickle" in failures[0]["error"]
    assert not (out / "manifest.json").exists()  # no dataset while a log fails
    parts = sorted(p.name for p in (out / PARTS_DIR).iterdir() if (p / "manifest.json").is_file())
    assert len(parts) == 7
    # A part interrupted mid-write (its shard there, its manifest not) never counts: it is converted again.
    half = out / PARTS_DIR / LogJob("s2.pkl", str(src / "s2.pkl"), "train").key
    (half / "manifest.json").unlink()
    (src / "s5.pkl").write_bytes(good)
    summary = convert_pickles(src, out, rear_axle_offset=0.0)
    assert summary["timings"]["resumed_logs"] == 6  # s2 and s5 converted, the six others kept
    assert not (out / PARTS_DIR).exists()
    uninterrupted = convert_pickles(src, tmp_path / "clean", rear_axle_offset=0.0)
    assert summary["frames"] == uninterrupted["frames"]
    assert digest(out) == digest(tmp_path / "clean")


def test_bad_engine_input_is_named(pickles, tmp_path):
    with pytest.raises(Exception, match="--workers 0"):
        convert_pickles(pickles, tmp_path / "x", rear_axle_offset=0.0, workers=0)


def test_a_rerun_with_other_options_converts_every_log_again(pickles, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for path in sorted(pickles.glob("*.pkl"))[:4]:
        (src / path.name).write_bytes(path.read_bytes())
    good = (src / "s3.pkl").read_bytes()
    (src / "s3.pkl").write_bytes(b"not yet copied")
    out = tmp_path / "out"
    with pytest.raises(ScenarioError, match="1 of 4 logs failed"):
        convert_pickles(src, out, rear_axle_offset=0.0, frame_stride=10)
    (src / "s3.pkl").write_bytes(good)
    summary = convert_pickles(src, out, rear_axle_offset=0.0, frame_stride=5)  # not the parts' stride
    assert summary["timings"]["resumed_logs"] == 0
    convert_pickles(src, tmp_path / "clean", rear_axle_offset=0.0, frame_stride=5)
    assert digest(out) == digest(tmp_path / "clean")
