"""Ordered parallel map over worker processes, for simulation frames and stateless stages."""

from __future__ import annotations

import multiprocessing
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator

# One thread per worker for BLAS and OpenMP: busy-waiting thread pools of two processes
# fight over two cores (measured: 6.6 against 11.7 frames/s for the simulator).
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def ordered_map(fn: Callable, items: Iterable, workers: int, initializer: Callable, initargs: tuple,
                window: int | None = None) -> Iterator:
    """fn(item) for every item, in order, on `workers` spawned processes set up by initializer.

    At most `window` items are in flight, so a slow consumer never piles results up in memory.
    """
    ctx = multiprocessing.get_context("spawn")  # open3d, torch and threads do not survive fork
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})  # read by the workers as they start
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer, initargs=initargs) as pool:
            it = iter(items)
            pending = deque()
            for item in it:
                pending.append(pool.submit(fn, item))
                if len(pending) >= (window or 3 * workers):
                    break
            while pending:
                result = pending.popleft().result()
                for item in it:
                    pending.append(pool.submit(fn, item))
                    break
                yield result
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
