"""A sweep that shows where it is: the dry run prints exactly what then runs, run.json holds every stage's times,
the progress file a run's process writes, the display's line and ETA, and the report's cost table."""

import io
import json
import os
import shlex
import time

from test_sweep import stub_sweep

from redlight import progress
from redlight.report.cost import cost_section
from redlight.sweep import dry_run, load_sweep, run_sweep
from redlight.sweep_progress import SweepDisplay, estimate_remaining


def _commands(text: str) -> list[list[str]]:
    """The commands of a dry run's lines, without their environment prefix."""
    out = []
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        words = shlex.split(line)
        out.append([w for w in words if not ("=" in w.split("/")[0] and w.split("=")[0].isupper())])
    return out


def test_the_dry_run_prints_exactly_what_the_sweep_then_runs(tmp_path):
    sweep = load_sweep(stub_sweep(tmp_path), tmp_path / "runs", seeds=[0, 1], closed_loop=3)
    text = io.StringIO()
    dry_run(sweep, out=text, only=[1])
    assert "# seed1 (new)" in text.getvalue() and "seed0" not in text.getvalue()  # --only is honoured
    planned = _commands(text.getvalue())
    assert [c[2] for c in planned] == ["fit", "test"]
    assert any(w.endswith("checkpoints/last.ckpt") for w in planned[1])  # the final weights: one budget for all
    assert run_sweep(sweep, only=[1], out=open(os.devnull, "w")) == 0
    run = tmp_path / "runs" / "stub" / "seed1"
    executed = [shlex.split(next(line[2:] for line in (run / f"{stage}.log").read_text().splitlines()
                                 if line.startswith("$ "))) for stage in ("fit", "test")]
    assert planned == executed
    again = io.StringIO()
    dry_run(sweep, out=again, only=[1])
    assert _commands(again.getvalue()) == [] and "(finished: nothing to run)" in again.getvalue()


def test_run_json_records_each_stage_and_the_sweep_its_wall_time(tmp_path):
    sweep = load_sweep(stub_sweep(tmp_path), tmp_path / "runs")
    began = time.time()
    assert run_sweep(sweep, out=open(os.devnull, "w")) == 0
    wall = time.time() - began
    total = 0.0
    for name in ("seed0", "seed1"):
        info = json.loads((tmp_path / "runs" / "stub" / name / "run.json").read_text())
        assert info["status"] == "finished" and set(info["stages"]) == {"fit", "test"}
        for record in info["stages"].values():
            assert record["returncode"] == 0 and record["seconds"] > 0 and record["start"] < record["end"]
            total += record["seconds"]
        assert info["machine"]["cores"] == os.cpu_count() and info["machine"]["cpu_capability"]
    record = json.loads((tmp_path / "runs" / "stub" / "sweep.json").read_text())
    assert 0 < total <= record["seconds"] <= wall + 0.01
    assert record["runs"] == {"seed0": "finished", "seed1": "finished"}


def test_the_progress_file_starts_and_ends_stages(tmp_path, monkeypatch):
    path = tmp_path / "progress.json"
    monkeypatch.setenv(progress.PROGRESS_ENV, str(path))
    monkeypatch.setattr(progress, "_state", {"stages": {}, "current": None, "written": 0.0})
    progress.report("data", 10, 40, "sequences")
    progress.report("data", 40, 40, "sequences")
    progress.report("fit", 1, 600, "steps")
    state = progress.read(path)
    assert state["current"] == "fit" and state["stages"]["data"]["done"] == 40
    assert state["stages"]["data"]["end"] <= state["stages"]["fit"]["start"]
    progress.finish("fit")
    assert progress.read(path)["current"] is None and "end" in progress.read(path)["stages"]["fit"]
    monkeypatch.delenv(progress.PROGRESS_ENV)
    progress.report("test", 1, 2, "batches")  # without the variable: nothing written
    assert "test" not in progress.read(path)["stages"]


def test_the_eta_adds_the_fit_left_and_the_runs_to_come():
    now = time.time()
    finished = [{"fit": {"seconds": 100.0, "steps_per_s": 6.0}, "test": {"seconds": 20.0}}]
    fit = {"done": 300, "total": 600, "start": now - 50.0, "since": now - 50.0, "seconds": 0.0, "first": 0}
    # 300 steps left at 6 steps/s, the test after it (20 s), then two runs of 120 s.
    eta = estimate_remaining(finished, [{"stage": "fit", "started": now - 50.0, "fit": fit}], 2)
    assert abs(eta - (50.0 + 20.0 + 240.0)) < 0.5
    assert estimate_remaining([], [{"stage": "data", "started": now, "fit": None}], 1) is None  # nothing measured
    # A faster run (a blind bound) does not predict the camera runs after it.
    blind = {"fit": {"seconds": 40.0, "steps_per_s": 15.0}, "test": {"seconds": 10.0}}
    assert estimate_remaining([blind, *finished], [], 1) == 120.0


def test_the_eta_counts_the_parallel_slots():
    """4 slots, 4 runs halfway through their fits of 100 s (+20 s of test): each ends in 70 s, side by side,
    not one after another (280 s); 2 pending runs of 120 s then start in the first two slots to free."""
    now = time.time()
    finished = [{"fit": {"seconds": 100.0, "steps_per_s": 6.0}, "test": {"seconds": 20.0}}]
    fit = {"done": 300, "total": 600, "start": now - 50.0, "since": now - 50.0, "seconds": 0.0, "first": 0}
    halfway = [{"stage": "fit", "started": now - 50.0, "fit": dict(fit)} for _ in range(4)]
    assert abs(estimate_remaining(finished, halfway, 0, slots=4) - 70.0) < 0.5
    assert abs(estimate_remaining(finished, halfway, 2, slots=4) - 190.0) < 0.5
    assert abs(estimate_remaining(finished, halfway[:1], 0, slots=1) - 70.0) < 0.5
    # Idle slots start pending runs at once: 5 runs on 2 slots take 3 rounds of 120 s.
    assert estimate_remaining(finished, [], 5, slots=2) == 360.0


def test_the_display_line_and_its_plain_lines_in_a_log(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "progress.json").write_text(json.dumps({"current": "fit", "stages": {
        "fit": {"start": time.time() - 10, "done": 240, "total": 600, "unit": "steps"}}}))
    out = io.StringIO()
    display = SweepDisplay(6, out, tty=False)
    display.skipped("blind-seed0")
    display.start("baseline-seed0", folder)
    line = display.line()
    display.close()
    assert line.startswith("sweep 1/6 runs | baseline-seed0: fit 240/600 steps | elapsed ")
    assert line.endswith("ETA --")  # no finished run of this sweep yet to say how long the rest takes
    assert out.getvalue().splitlines() == ["[skip] blind-seed0: finished", "[start] baseline-seed0"]


def test_the_report_cost_table_and_its_machine_warning(tmp_path):
    class Run:
        def __init__(self, name, cpu):
            self.name, self.folder = name, tmp_path / name
            self.folder.mkdir()
            (self.folder / "run.json").write_text(json.dumps({"stages": {
                "fit": {"seconds": 300.0, "steps_per_s": 2.0}, "fit/data": {"seconds": 100.0},
                "test": {"seconds": 60.0}, "test/closed-loop (policy)": {"seconds": 40.0},
                "dagger/closed-loop (policy)": {"seconds": 30.0}},
                "machine": {"cpu": cpu, "cpu_capability": "AVX2", "cores": 2, "torch_threads": 2, "device": "cpu"}}))

    (tmp_path / "sweep.json").write_text(json.dumps({"seconds": 730.0, "start": "a", "end": "b"}))
    lines = cost_section([Run("a-seed0", "AMD EPYC"), Run("b-seed0", "Intel Xeon")], tmp_path)
    text = "\n".join(lines)
    assert "| a-seed0 | 300 (2.00 steps/s) | 100 | 60 | 40 | - | 0 | 360 |" in text
    assert "The stages sum to 720 s; the last `redlight sweep` took 730 s" in text
    assert "Warning: these runs ran on different machines" in text


def test_a_busy_core_is_measured_and_warned_of():
    import subprocess
    import sys

    from redlight.sweep_progress import busy_cores, busy_warning

    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        busy = busy_cores(0.5)
    finally:
        hog.kill()
    assert busy is not None and busy >= 0.7  # the spinning process's core
    assert "other processes use" in busy_warning(busy, 2) and busy_warning(0.1, 2) is None


def test_data_generation_reports_its_sequences(tmp_path, monkeypatch):
    from redlight.data.synthetic.generate import generate_dataset

    path = tmp_path / "progress.json"
    monkeypatch.setenv(progress.PROGRESS_ENV, str(path))
    monkeypatch.setattr(progress, "_state", {"stages": {}, "current": None, "written": 0.0})
    generate_dataset(tmp_path / "data", sequences=4, seed=1, workers=1, progress=False)
    data = progress.read(path)["stages"]["data"]
    assert (data["done"], data["total"], data["unit"]) == (4, 4, "sequences") and data["end"] >= data["start"]


def test_a_stage_entered_again_adds_its_time_and_a_resumed_fit_its_rate(tmp_path, monkeypatch):
    path = tmp_path / "progress.json"
    monkeypatch.setenv(progress.PROGRESS_ENV, str(path))
    monkeypatch.setattr(progress, "_state", {"stages": {}, "current": None, "written": 0.0})
    clock = iter([100.0, 101.0, 105.0, 106.0, 110.0, 111.0, 111.0])
    monkeypatch.setattr(progress.time, "time", lambda: next(clock))
    progress.report("fit", 8000, 10000, "steps")  # resumed at step 8000 (t = 100)
    progress.report("closed-loop (policy)", 0, 10, "scenarios")  # t = 101: the fit's interval ends
    progress.report("fit", 8100, 10000, "steps")  # t = 105: entered again
    progress.finish("fit")  # t = 106
    fit = progress.read(path)["stages"]["fit"]
    assert fit["seconds"] == 2.0 and fit["first"] == 8000 and fit["done"] == 8100  # 1 s + 1 s, 100 steps
