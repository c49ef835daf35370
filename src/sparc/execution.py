"""Where shards run: in this process, in local worker processes, or on a cluster.

Everything that fans out (Monte Carlo shards, sweep runs) takes a
``concurrent.futures.Executor``. Results never depend on the executor: every shard carries
its own seed, and results are gathered in shard order.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor

from sparc._validation import check_positive_int
from sparc.errors import ConfigError

__all__ = ["local_executor", "default_workers", "set_threads", "dask_executor"]


def default_workers() -> int:
    """Worker processes to use by default: the CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def set_threads(threads: int | None, option: str = "--threads") -> None:
    """Set the PyTorch threads of this process (``None``: keep PyTorch's default)."""
    if threads is None:
        return
    threads = check_positive_int(threads, option)
    import torch

    torch.set_num_threads(threads)


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def local_executor(workers: int | None = None, *, threads_per_worker: int = 1) -> Executor | None:
    """A pool of ``workers`` local processes (started with ``spawn``), or None for ``workers == 1``
    (run in this process). Each worker uses ``threads_per_worker`` PyTorch threads."""
    workers = default_workers() if workers is None else workers
    check_positive_int(workers, "workers")
    if workers == 1:
        return None
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(threads_per_worker,))


def _distributed():
    try:
        import distributed
    except ImportError as exc:
        raise ImportError("Dask execution needs dask.distributed, an optional extra: "
                          "pip install 'sparc[distributed]'") from exc
    return distributed


class _DaskExecutor(Executor):
    """``client.get_executor()`` that also closes the client, and the cluster it started, on shutdown."""

    def __init__(self, client, cluster, retries: int):
        self.client = client
        self._cluster = cluster
        self._executor = client.get_executor(retries=retries)

    def submit(self, fn, /, *args, **kwargs):
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Wait for the submitted tasks (unless ``cancel_futures``: closing the client drops them), then close."""
        self._executor.shutdown(wait=wait and not cancel_futures)
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def dask_executor(scheduler: str | None = None, cluster: str | None = None, *, workers: int | None = None,
                  threads_per_worker: int = 1, retries: int = 2) -> Executor:
    """A ``concurrent.futures.Executor`` on Dask: ``distributed.Client(...).get_executor()``.

    ``scheduler``: the address of a running ``dask scheduler`` (``"tcp://host:8786"``), whose
    ``dask worker`` processes run the tasks. ``cluster="local"`` (or neither argument): a new
    ``LocalCluster`` of ``workers`` processes (default: all CPUs) with ``threads_per_worker``
    threads each. A task whose worker dies is rescheduled by Dask; one that raises is retried
    ``retries`` times. ``shutdown()`` closes the client and the cluster it started. Needs the
    optional extra ``sparc[distributed]``.
    """
    if scheduler is not None and cluster is not None:
        raise ConfigError(f"give a scheduler address or a cluster, not both; got scheduler={scheduler!r}, "
                          f"cluster={cluster!r}")
    if cluster not in (None, "local"):
        raise ConfigError(f"unknown cluster {cluster!r}; choose 'local' (a LocalCluster), or pass the address of "
                          "a running scheduler as scheduler=")
    check_positive_int(retries, "retries", minimum=0)
    distributed = _distributed()
    if scheduler is not None:
        if workers is not None:
            raise ConfigError(f"workers applies to a LocalCluster; got workers={workers!r} with scheduler "
                              f"{scheduler!r}, whose workers are the `dask worker` processes started for it")
        return _DaskExecutor(distributed.Client(scheduler), None, retries)
    workers = default_workers() if workers is None else workers
    check_positive_int(workers, "workers")
    local = distributed.LocalCluster(n_workers=workers, threads_per_worker=threads_per_worker, processes=True)
    try:
        return _DaskExecutor(distributed.Client(local), local, retries)
    except BaseException:
        local.close()
        raise
