"""Timing helpers shared by the profiling scripts (benchmarks/profile_splat.py, benchmarks/profile_policy_step.py):
a timestamped log, the median of repeated calls to ``block_until_ready``, and compiling many lowered programs in
parallel threads."""

from __future__ import annotations

import statistics
import time
from concurrent.futures import ThreadPoolExecutor

T0 = time.perf_counter()  # the script's start (this module is imported first thing)


def log(*a):
    print(f"[{time.perf_counter() - T0:7.1f}s]", *a, flush=True)


def measure(fn, args, reps: int, max_s: float, min_reps: int = 3) -> tuple[float, int]:
    """Median ms of ``fn(*args)``, each call to block_until_ready, and the number of calls timed. The caller has
    run ``fn`` once already (warm-up); the first timed call sets how many fit in ``max_s`` (>= min_reps)."""
    import jax

    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    ts = [time.perf_counter() - t]
    n = max(min_reps, min(reps, int(max_s / max(ts[0], 1e-6))))
    for _ in range(n - 1):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3, n


def compile_all(lowered: dict, workers: int, options=None) -> dict:
    """name -> (compiled or Exception, seconds); the XLA compiles run in a thread pool (they release the GIL), and
    one that fails there is tried again alone."""

    def one(item):
        name, low = item
        t = time.perf_counter()
        try:
            return name, (low.compile(options) if options else low.compile()), time.perf_counter() - t
        except Exception as e:  # reported in the table, the other stages go on
            return name, e, time.perf_counter() - t

    with ThreadPoolExecutor(max(1, workers)) as ex:
        out = {name: (c, s) for name, c, s in ex.map(one, lowered.items())}
    for name, (c, _) in list(out.items()):  # a failure in a thread: try once more alone, in this thread
        if isinstance(c, Exception) and workers > 1:
            log(f"  {name}: compile failed in a thread ({type(c).__name__}); retrying serially")
            out[name] = one((name, lowered[name]))[1:]
    return out
