"""Run independent simulations in local processes or on a Dask cluster, reporting each finished run."""
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed


def default_jobs(n=0):
    """``n`` if given, else up to 2 processes (this machine's cores)."""
    return max(1, n if n else min(os.cpu_count() or 1, 2))


def run_all(fn, items, jobs=0, scheduler=None, label=str, stream=None):
    """``[fn(item) for item in items]``, in order, computed in ``jobs`` processes or on the Dask
    scheduler at ``scheduler`` (e.g. ``tcp://127.0.0.1:8786``); one progress line per finished run."""
    items = list(items)
    stream = stream or sys.stderr      # looked up per call: sys.stderr may be replaced (pytest capture)
    t0 = time.perf_counter()
    if scheduler:
        try:
            from dask.distributed import Client, as_completed as dask_completed
        except ImportError:
            raise RuntimeError("--scheduler needs dask.distributed (pip install 'evloc-drake[dask]'); "
                               "run without --scheduler to use local processes") from None
        with Client(scheduler) as client:
            futures = client.map(fn, items, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for done, fut in enumerate(dask_completed(futures), 1):
                print(f"[{done}/{len(items)}] {label(items[index[fut.key]])} done after "
                      f"{time.perf_counter() - t0:.1f} s (dask)", file=stream)
            return client.gather(futures)
    jobs = default_jobs(jobs)
    if jobs <= 1 or len(items) <= 1:
        out = []
        for done, item in enumerate(items, 1):
            out.append(fn(item))
            print(f"[{done}/{len(items)}] {label(item)} done after {time.perf_counter() - t0:.1f} s", file=stream)
        return out
    out = [None] * len(items)
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        futures = {ex.submit(fn, item): i for i, item in enumerate(items)}
        for done, fut in enumerate(as_completed(futures), 1):
            i = futures[fut]
            out[i] = fut.result()
            print(f"[{done}/{len(items)}] {label(items[i])} done after {time.perf_counter() - t0:.1f} s",
                  file=stream)
    return out
