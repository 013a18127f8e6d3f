"""Run a function on 2 CPU ranks with gloo (torch.multiprocessing.spawn), collecting each rank's result."""

from __future__ import annotations

import os
import pickle
import socket
import tempfile
import time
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
        dist.barrier()
    finally:
        dist.destroy_process_group()
    Path(out_dir, f"rank{rank}.pkl").write_bytes(pickle.dumps(result))


def run_on_ranks(fn, *args, world: int = 2, timeout_s: float = 120.0) -> list:
    """``[fn(0, world, *args), fn(1, world, *args), ...]`` run in a real gloo group.

    Fails (and kills the ranks) if they have not all finished within ``timeout_s``: a hang is a failure.
    """
    with tempfile.TemporaryDirectory() as out:
        ctx = mp.start_processes(_worker, args=(world, free_port(), fn, args, out), nprocs=world, join=False,
                                 start_method="spawn")
        deadline = time.monotonic() + timeout_s
        while not ctx.join(timeout=1.0):
            if time.monotonic() > deadline:
                for p in ctx.processes:
                    p.kill()
                raise TimeoutError(f"ranks did not finish within {timeout_s} s (hang?)")
        return [pickle.loads(Path(out, f"rank{r}.pkl").read_bytes()) for r in range(world)]
