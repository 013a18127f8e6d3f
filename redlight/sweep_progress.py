"""The sweep's one progress display, and the times it records.

One line: runs done of all, each active run with its stage and how far that stage is (the fit's step of its
max steps, data generation's sequences, the closed loop's scenarios), the time elapsed, and an ETA for the whole
sweep from the rates measured so far. On a terminal it is one line redrawn in place (tqdm); in a log file (CI,
SLURM) a plain line every ``LOG_INTERVAL_S``. The children's own output stays in each run's stage logs.

The ETA: an active fit's remaining steps at its measured step rate, plus, for its later stages and for every run
not started, the times finished runs took: those of the runs as fast as the latest finished one (a blind bound
trains faster than a camera model, so the camera runs that follow are predicted from a camera run).
"""

from __future__ import annotations

import platform
import sys
import threading
import time
from pathlib import Path

from redlight import progress

LOG_INTERVAL_S = 30.0
TTY_INTERVAL_S = 1.0
STAGE_ORDER = ("fit", "test", "closed-loop", "dagger", "dagger-control")


def machine(visible_gpus: str | None = None) -> dict:
    """What the run's numbers depend on: cores, the CPU's model, torch's threads and CPU kernels' instruction set,
    and the device (the first of ``visible_gpus``, a ``CUDA_VISIBLE_DEVICES`` value, where given)."""
    import torch

    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return {"cores": os.cpu_count(), "cpu": model, "torch_threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "device": _device(torch, visible_gpus)}


def _device(torch, visible_gpus: str | None) -> str:
    if not torch.cuda.is_available():
        return "cpu"
    first = (visible_gpus or "0").split(",")[0].strip()
    return torch.cuda.get_device_name(int(first)) if first.isdigit() else f"cuda ({first})"


BUSY_SHARE = 0.5
"""Other processes using this many cores or more make the sweep warn (``busy_cores``)."""


def busy_cores(interval_s: float = 0.5) -> float | None:
    """Cores in use over ``interval_s``, from ``/proc/stat`` (None where there is none): taken before a run
    starts, this is what other processes use. On 2 cores a 2-thread training step of the tiny model runs 3.4x
    slower beside one busy process (OpenMP's threads wait on the taken core); OpenMP's passive wait makes that
    1.4x but costs 8% on an idle machine, and one thread 0.9x, at other numbers (``bench_busy_machine.py``). So
    the sweep warns, and leaves the threads, and so the numbers, as they are."""
    def sample():
        fields = [float(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return sum(fields), fields[3] + (fields[4] if len(fields) > 4 else 0.0)

    try:
        total0, idle0 = sample()
        time.sleep(interval_s)
        total1, idle1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    import os

    spent = total1 - total0
    return 0.0 if spent <= 0 else (1.0 - (idle1 - idle0) / spent) * (os.cpu_count() or 1)


def busy_warning(busy: float | None, cores: int | None) -> str | None:
    """The warning for ``busy`` cores in use by others, or None."""
    if busy is None or busy < BUSY_SHARE:
        return None
    return (f"warning: other processes use {busy:.1f} of {cores} cores; torch's threads wait on taken cores (a "
            "2-thread step ran 3.4x slower beside one busy process). Free the cores, or set OMP_NUM_THREADS to the "
            "free ones (other numbers than an idle run's)")


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "--"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


def run_seconds(stages: dict) -> float:
    """A run's wall time over its top-level stages (those the sweep ran: fit, test, closed loop, DAgger)."""
    return float(sum(rec.get("seconds", 0.0) for name, rec in stages.items() if name in STAGE_ORDER))


def work_seconds(stages: dict) -> float:
    """``run_seconds`` without data generation (done inside the first run's fit, once for the sweep)."""
    return run_seconds(stages) - float((stages.get("fit/data") or {}).get("seconds", 0.0))


def estimate_remaining(finished: list[dict], active: list[dict], pending: int, slots: int = 1) -> float | None:
    """Wall seconds left: ``finished`` are the finished runs' stage records (this sweep's), ``active`` the running
    runs' (their stage, its progress and start), ``pending`` the runs not started, ``slots`` the runs that run at
    once (``--parallel``). Each active run ends after its own remaining time; each pending run then takes the
    slot that frees first. None until a rate is measured."""
    if finished:
        latest = finished[-1]
        rate = _steps_per_s(latest)
        alike = [f for f in finished if rate is None or _steps_per_s(f) is None
                 or 1 / 1.5 <= _steps_per_s(f) / rate <= 1.5]
        per_run = sum(work_seconds(f) for f in alike) / len(alike)
        after_fit = sum(run_seconds({k: v for k, v in f.items() if k != "fit"}) for f in alike) / len(alike)
    else:
        per_run = after_fit = None
    ends = []  # when each slot frees, from now
    for run in active:
        fit = run.get("fit")
        steps = (fit or {}).get("done", 0) - (fit or {}).get("first", 0)  # a resumed fit's restored steps excluded
        if run.get("stage") == "fit" and fit and fit.get("total") and steps > 0:
            left = (fit["total"] - fit["done"]) / (steps / max(progress.seconds(fit), 1e-9))
            if after_fit is None:
                return None
            ends.append(left + after_fit)
        elif per_run is None:
            return None
        else:
            ends.append(max(per_run - (time.time() - run["started"]), 0.0))
    if pending:
        if per_run is None:
            return None
        ends += [0.0] * max(slots - len(ends), 0)  # idle slots take pending runs at once
        for _ in range(pending):
            first = ends.index(min(ends))
            ends[first] += per_run
    return max(ends, default=0.0)


def _steps_per_s(stages: dict) -> float | None:
    fit = stages.get("fit") or {}
    return fit.get("steps_per_s")


class SweepDisplay:
    """The live display of one sweep run: ``start``/``done`` as runs begin and end, ``message`` for a line above
    it, ``close`` at the end. ``runs``: the number of runs this invocation covers; ``slots``: how many run at
    once (``--parallel``), which the ETA divides them among."""

    def __init__(self, runs: int, out=sys.stdout, tty: bool | None = None, slots: int = 1):
        self.total, self.out, self.slots = runs, out, max(1, slots)
        self.tty = out.isatty() if tty is None else tty
        self.began = time.time()
        self.finished: list[dict] = []
        self.done = 0
        self.active: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._bar = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=runs, file=out, bar_format="{desc}", dynamic_ncols=True, leave=True)
        self._last_line = 0.0
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def start(self, name: str, folder: Path) -> None:
        with self._lock:
            self.active[name] = {"folder": Path(folder), "started": time.time()}
        self.message(f"[start] {name}")

    def done_run(self, name: str, status: str, stages: dict | None) -> None:
        with self._lock:
            self.active.pop(name, None)
            self.done += 1
            if status == "finished" and stages:
                self.finished.append(stages)
        self.message(f"[{status}] {name}")

    def skipped(self, name: str) -> None:
        with self._lock:
            self.done += 1
        self.message(f"[skip] {name}: finished")

    def message(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=self.out)
        else:
            print(text, file=self.out, flush=True)

    def line(self) -> str:
        """The status line now."""
        with self._lock:
            parts, active = [], []
            for name, run in self.active.items():
                state = progress.read(run["folder"] / "progress.json") or {}
                stage = state.get("current")
                record = (state.get("stages") or {}).get(stage) or {}
                where = stage or "starting"
                if record.get("total"):
                    where += f" {record['done']}/{record['total']} {record.get('unit', '')}".rstrip()
                parts.append(f"{name}: {where}")
                active.append({"stage": stage, "started": run["started"],
                               "fit": record if stage == "fit" else None})
            pending = self.total - self.done - len(self.active)
            eta = estimate_remaining(self.finished, active, pending, self.slots)
        return (f"sweep {self.done}/{self.total} runs | {'; '.join(parts) or 'idle'} | elapsed "
                f"{_clock(time.time() - self.began)} | ETA {_clock(eta)}")

    def _loop(self) -> None:
        while not self._stop.wait(TTY_INTERVAL_S if self.tty else 1.0):
            if self.tty:
                self._bar.set_description_str(self.line())
            elif time.time() - self._last_line >= LOG_INTERVAL_S:
                self._last_line = time.time()
                print(self.line(), file=self.out, flush=True)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        if self._bar is not None:
            self._bar.set_description_str(self.line())
            self._bar.close()
