"""One interface for the builder's parallel work, with three back-ends.

* ``local``: in this process, one task after the other (the reference, and the debugger's
  friend);
* ``processes``: a local process pool (``spawn``: pycolmap/open3d/OpenMP state does not survive
  a fork);
* ``dask://HOST:PORT``: an existing Dask distributed scheduler (a ``dask-jobqueue`` cluster, or
  ``dask scheduler`` + workers), or any :class:`distributed.Client` / ``LocalCluster`` handed in.

Tasks are module-level functions of plain arguments (paths, numbers, dicts) that write their
outputs atomically and return a small picklable summary. They must be idempotent and
deterministic: the same arguments give the same bytes whichever back-end and worker runs them,
so a build through Dask publishes the same MANIFEST as a local one. Workers of the Dask and
process back-ends must see the same file system paths as the builder.

:meth:`Executor.map` yields ``(index, result)`` as tasks finish (for progress and the kill hook)
and :meth:`Executor.run_all` returns the results in input order.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from ..errors import InputError

__all__ = ["Executor", "LocalExecutor", "ProcessExecutor", "DaskExecutor", "make_executor"]


def _init_worker() -> None:
    # One BLAS/OpenCV thread per task: the pool already uses the cores, and oversubscription
    # on a 2-core machine shared with others only adds context switches.
    import cv2

    cv2.setNumThreads(1)


class Executor:
    """Base class. ``workers`` is the parallelism the back-end offers (for chunking)."""

    name = "base"
    workers = 1

    def submit_many(self, fn: Callable, argss: list[tuple]) -> Iterator[tuple[int, Any]]:
        raise NotImplementedError

    def map(self, fn: Callable, argss: Iterable[tuple], *, desc: str = "", on_done=None) -> Iterator[tuple[int, Any]]:
        """Run ``fn(*args)`` for every ``args``; yield ``(i, result)`` in completion order with
        a tqdm bar. ``on_done(i, result)`` runs in this process after each task."""
        from tqdm.auto import tqdm

        argss = list(argss)
        with tqdm(total=len(argss), desc=desc or getattr(fn, "__name__", "tasks"), unit="task",
                  leave=False, disable=None, dynamic_ncols=True) as bar:  # fmt: skip
            for i, res in self.submit_many(fn, argss):
                bar.update(1)
                if on_done is not None:
                    on_done(i, res)
                yield i, res

    def run_all(self, fn: Callable, argss: Iterable[tuple], *, desc: str = "", on_done=None) -> list:
        """Like :meth:`map` but returns the results in input order."""
        argss = list(argss)
        out: list = [None] * len(argss)
        for i, res in self.map(fn, argss, desc=desc, on_done=on_done):
            out[i] = res
        return out

    def run(self, fn: Callable, *args) -> Any:
        """One per-scene task (e.g. SfM of a scene) on the back-end."""
        return next(iter(self.submit_many(fn, [args])))[1]

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def describe(self) -> str:
        return f"{self.name} ({self.workers} workers)"


class LocalExecutor(Executor):
    name = "local"

    def submit_many(self, fn, argss):
        for i, args in enumerate(argss):
            yield i, fn(*args)


class ProcessExecutor(Executor):
    name = "processes"

    def __init__(self, workers: int | None = None):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = max(1, workers or os.cpu_count() or 1)
        self._pool = ProcessPoolExecutor(
            self.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker
        )

    def submit_many(self, fn, argss):
        from concurrent.futures import as_completed

        futs = {self._pool.submit(fn, *args): i for i, args in enumerate(argss)}
        try:
            for f in as_completed(futs):
                yield futs[f], f.result()
        finally:
            for f in futs:
                f.cancel()

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor(Executor):
    """Dask distributed. ``client`` may be a ``distributed.Client``, a cluster object
    (``LocalCluster``, a dask-jobqueue cluster) or a scheduler address ``tcp://HOST:PORT``."""

    name = "dask"

    def __init__(self, client):
        from distributed import Client

        self._own = False
        if isinstance(client, str):
            try:
                client = Client(client, timeout="10s")
            except OSError as e:
                raise InputError(f"--scheduler: cannot reach the Dask scheduler at {client} ({e})") from None
            self._own = True
        elif not isinstance(client, Client):  # a cluster object
            client = Client(client)
            self._own = True
        self.client = client
        info = client.scheduler_info()
        self.workers = max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))
        self.address = client.scheduler.address
        client.run(_init_worker)

    def submit_many(self, fn, argss):
        from distributed import as_completed

        # pure=False: a task is an action with side effects (files), never deduplicated.
        futs = [self.client.submit(fn, *args, pure=False) for args in argss]
        index = {f.key: i for i, f in enumerate(futs)}
        try:
            for f in as_completed(futs):
                yield index[f.key], f.result()
        finally:
            for f in futs:
                f.cancel()

    def describe(self):
        return f"dask {self.address} ({self.workers} threads)"

    def close(self):
        if self._own:
            self.client.close()


def make_executor(scheduler: str | Any = "local", workers: int | None = None) -> Executor:
    """``local``, ``processes`` (``workers`` processes, default the CPU count),
    ``dask://HOST:PORT`` / ``tcp://HOST:PORT`` (an existing scheduler), or a Dask
    ``Client``/cluster object."""
    if isinstance(scheduler, Executor):
        return scheduler
    if not isinstance(scheduler, str):
        return DaskExecutor(scheduler)
    if scheduler == "local":
        return LocalExecutor()
    if scheduler == "processes":
        return ProcessExecutor(workers)
    if scheduler.startswith("dask://"):
        return DaskExecutor("tcp://" + scheduler[len("dask://"):])
    if scheduler.startswith("tcp://"):
        return DaskExecutor(scheduler)
    raise InputError(f"--scheduler: expected local, processes or dask://HOST:PORT, got {scheduler!r}")
