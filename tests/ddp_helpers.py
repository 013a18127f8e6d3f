"""Run a function on 2 CPU ranks with gloo (torch.multiprocessing.spawn), collecting each rank's result."""

from __future__ import annotations

import os
import pickle
import socket
import tempfile
import time
import warnings
from pathlib import Path

import torch.distributed as dist
import torch.multiprocessing as mp


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, fn, args, out_dir: str) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        result = fn(rank, world, *args)
        # The result is written before the group is torn down: what a test asserts is the ranks' results.
        Path(out_dir, f"rank{rank}.tmp").write_bytes(pickle.dumps(result))
        os.replace(Path(out_dir, f"rank{rank}.tmp"), Path(out_dir, f"rank{rank}.pkl"))
        dist.barrier()
    finally:
        dist.destroy_process_group()


def run_on_ranks(fn, *args, world: int = 2, timeout_s: float = 120.0) -> list:
    """``[fn(0, world, *args), fn(1, world, *args), ...]`` run in a real gloo group.

    Fails (and kills the ranks) if they have not all finished within ``timeout_s``: a hang is a failure.
    """
    with tempfile.TemporaryDirectory() as out:
        ctx = mp.start_processes(_worker, args=(world, free_port(), fn, args, out), nprocs=world, join=False,
                                 start_method="spawn")
        deadline = time.monotonic() + timeout_s
        try:
            while not ctx.join(timeout=1.0):
                if time.monotonic() > deadline:
                    for p in ctx.processes:
                        p.kill()
                    raise TimeoutError(f"ranks did not finish within {timeout_s} s (hang?)")
        except mp.ProcessExitedException as err:
            # gloo sometimes aborts in its own teardown ("terminate called without an active exception", about
            # one run of the suite in five), after every rank passed the barrier with its result written. Then
            # the results stand; a rank that died before writing its result still fails the test.
            if not err.signal_name or not all(Path(out, f"rank{r}.pkl").is_file() for r in range(world)):
                raise
            for p in ctx.processes:
                p.join(timeout=10)
            warnings.warn(f"a rank died in gloo's teardown ({err}) after every rank wrote its result",
                          RuntimeWarning, stacklevel=2)
        return [pickle.loads(Path(out, f"rank{r}.pkl").read_bytes()) for r in range(world)]
