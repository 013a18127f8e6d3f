"""A training step on a busy machine: the tiny Full model's step (batch 32) timed alone and beside one process
that keeps a core busy, at torch's default threads (every core), with OpenMP's passive wait policy, and at one
thread. Each setting runs in a fresh process (OpenMP reads its environment once), one run, medians of 8 steps.

OpenMP's worker threads spin while they wait for work. With a core taken, the thread on it waits for the other
process's time slice at every parallel region, and the spinning thread beside it burns the rest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from common import ROOT, write_result

STEP = """
import json, time, torch, sys
sys.path.insert(0, "benchmarks")
from bench_train import _batches, _step_fn
step = _step_fn(True, _batches(4))
for _ in range(2):
    step()
times = []
for _ in range(8):
    t = time.perf_counter(); step(); times.append(time.perf_counter() - t)
times.sort()
print(json.dumps({"step_s": times[len(times) // 2], "threads": torch.get_num_threads()}))
"""


def _step(env: dict) -> dict:
    done = subprocess.run([sys.executable, "-c", STEP], capture_output=True, text=True, cwd=str(ROOT),
                          env={**os.environ, **env}, timeout=900)
    if done.returncode:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> dict:
    settings = {"default": {}, "passive_wait": {"OMP_WAIT_POLICY": "PASSIVE"}, "one_thread": {"OMP_NUM_THREADS": "1"}}
    out = {"cores": os.cpu_count()}
    for busy in (False, True):
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
        try:
            time.sleep(0.5 if busy else 0)
            for name, env in settings.items():
                out[f"{'busy' if busy else 'idle'}_{name}"] = _step(env)
        finally:
            if hog is not None:
                hog.kill()
    for name in settings:
        out[f"{name}_busy_over_idle"] = round(out[f"busy_{name}"]["step_s"] / out[f"idle_{name}"]["step_s"], 2)
    return write_result("busy_machine", out)


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
