"""Where the runs fly: worker processes on this machine, or a Dask cluster.

Both engines take the same runs and hand each finished row to ``on_row`` in the
order runs finish; neither changes what a run computes (a run's digest depends only
on its config), so the same spec gives the same rows either way.

- ``local``: a pool of forked worker processes (they inherit this process's loaded
  flights and compiled code, so a worker's start costs nothing); SIGINT is the
  parent's to handle, workers ignore it.
- ``dask``: ``distributed``; a scheduler address, or a ``LocalCluster`` started here on
  loopback. Optional: ``pip install '.[sweep]'``.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from hil.tools.sweep.runner import run_one, warm
from hil.tools.sweep.spec import Run

OnRow = Callable[[dict[str, Any]], None]
MAX_WORKERS = 64


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the sweep
    # a SIGKILLed parent cannot stop its pool: the kernel does (else the workers would
    # wait on the dead parent's queue forever)
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() == 1:  # the parent died before the prctl took
            os._exit(1)


def run_local(runs: Sequence[Run], workers: int, on_row: OnRow) -> None:
    """Fly ``runs`` on ``workers`` forked processes (1: in this process)."""
    if not runs:
        return
    warm(runs[0].config, runs[0].flight)  # compiled once, inherited by every worker
    if workers <= 1:
        for r in runs:
            on_row(run_one(r))
        return
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                             initializer=_worker_init)
    pending = iter(runs)
    inflight = set()
    try:
        # keep a few runs queued per worker: enough to never idle, few to lose on a kill
        for r in pending:
            inflight.add(ex.submit(run_one, r))
            if len(inflight) >= 2 * workers:
                break
        while inflight:
            done, inflight = wait(inflight, return_when=FIRST_COMPLETED)
            for fut in done:
                on_row(fut.result())
                nxt = next(pending, None)
                if nxt is not None:
                    inflight.add(ex.submit(run_one, nxt))
    except BaseException:
        # interrupted: what finished is on file; the runs in flight are lost
        for p in list(getattr(ex, "_processes", {}).values()):
            p.kill()
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def run_dask(runs: Sequence[Run], workers: int, on_row: OnRow,
             scheduler: str | None = None) -> None:
    """Fly ``runs`` on a Dask cluster: ``scheduler`` (address), or a LocalCluster of
    ``workers`` single-threaded processes on 127.0.0.1."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise RuntimeError("the dask engine needs distributed: pip install '.[sweep]'") from exc
    if not runs:
        return
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                               processes=True, host="127.0.0.1", dashboard_address=None,
                               silence_logs=40)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        client.run(warm, runs[0].config, runs[0].flight)
        futs = [client.submit(run_one, r, key=f"run-{r.run_id}", pure=False) for r in runs]
        try:
            for fut in as_completed(futs):
                on_row(fut.result())
        except BaseException:
            client.cancel(futs)
            raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


ENGINES = ("local", "dask")
