"""Where the chunks run: in this process (serial), on our own Dask ``LocalCluster``, or on an
external Dask scheduler, behind one small interface (:class:`ChunkExecutor`).

Every executor first runs :func:`pipeline.labelling.worker.warm_worker` once per worker (a worker
that cannot read the inputs stops the build with one error naming it), calls ``on_ready``, then
runs every pending chunk and hands each chunk's summary to ``on_done``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Protocol

from pipeline.labelling.manifest import BuildError, format_exception
from pipeline.labelling.worker import ChunkSpec, close_rule_processes, run_chunk, warm_worker

ChunkTask = Callable[[ChunkSpec], dict]


class ChunkExecutor(Protocol):
    def run(self, pending: Sequence[ChunkSpec], locations: tuple[str, ...], on_done: Callable[[dict], None],
            on_ready: Callable[[], None], task: ChunkTask = run_chunk) -> None:
        """Warm the workers, call ``on_ready``, run ``task`` on every spec, ``on_done`` each result."""


def make_executor(workers: int | None, scheduler: str | None, say: Callable[[str], None],
                  scheduler_file: str | None = None) -> ChunkExecutor:
    """``workers == 0`` without a scheduler: in-process; else Dask (``scheduler`` or
    ``scheduler_file``, else a LocalCluster)."""
    if workers == 0 and not scheduler and not scheduler_file:
        return SerialExecutor()
    return DaskExecutor(workers=workers, scheduler=scheduler, say=say, scheduler_file=scheduler_file)


class SerialExecutor:
    """Every chunk in this process; the rule processes are stopped when it ends."""

    def run(self, pending, locations, on_done, on_ready, task: ChunkTask = run_chunk) -> None:
        try:
            warm_worker(pending[0], locations)
            on_ready()
            for spec in pending:
                on_done(task(spec))
        finally:
            close_rule_processes()


class DaskExecutor:
    """Chunks as Dask tasks: on the external ``scheduler``, else on a LocalCluster of ``workers``
    processes (one per core when None) that lives for this run."""

    def __init__(self, workers: int | None, scheduler: str | None, say: Callable[[str], None],
                 scheduler_file: str | None = None):
        self.workers = workers
        self.scheduler = scheduler
        self.scheduler_file = scheduler_file
        self.say = say

    def run(self, pending, locations, on_done, on_ready, task: ChunkTask = run_chunk) -> None:
        import logging

        from distributed import Client, LocalCluster, as_completed

        cluster = None
        if self.scheduler or self.scheduler_file:
            where = self.scheduler or f"--scheduler-file {self.scheduler_file}"
            try:
                client = (Client(self.scheduler, timeout="10s") if self.scheduler
                          else Client(scheduler_file=self.scheduler_file, timeout="10s"))
            except (OSError, TimeoutError, ValueError) as exc:  # ValueError: not a scheduler file
                raise BuildError(f"cannot reach the Dask scheduler at {where}: {type(exc).__name__}: {exc}") from None
        else:
            import dask

            n_workers = self.workers or os.cpu_count() or 1
            # The workers' statistical profiler samples every thread's stack each 10 ms; on a
            # 2-core machine that costs the labelling ~5 % (a 2-worker LocalCluster probe: 1.78-1.86x
            # over one process with it on, 1.90-1.93x off). The Nanny hands this config to the
            # worker processes it spawns. The dashboard works, without its profile tab.
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                cluster = LocalCluster(
                    processes=True,
                    n_workers=n_workers,
                    threads_per_worker=1,
                    # without bokeh the dashboard's pages only say "Dask needs bokeh": no server, no link
                    dashboard_address="127.0.0.1:0" if _has_bokeh() else None,
                    silence_logs=logging.ERROR,
                )
            client = Client(cluster)
        try:
            if self.scheduler or self.scheduler_file or _has_bokeh():
                self.say(f"Dask dashboard: {client.dashboard_link}")
            warm_workers(client, pending[0], locations)
            on_ready()
            futures = [client.submit(task, spec, key=f"chunk-{spec.split}-{spec.shard}-{os.getpid()}", pure=False)
                       for spec in pending]
            first_error: BaseException | None = None
            for fut in as_completed(futures):
                try:
                    on_done(fut.result())
                except Exception as exc:
                    first_error = first_error or exc
            if first_error is not None:
                raise first_error
        finally:
            if cluster is not None:
                _quiet_shutdown(client)
            client.close()
            if cluster is not None:
                cluster.close()


def _has_bokeh() -> bool:
    """Whether the Dask dashboard can show anything (it needs bokeh, which is optional)."""
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


def warm_workers(client, spec: ChunkSpec, locations: tuple[str, ...] = ()) -> None:
    """Run :func:`warm_worker` once on every worker connected now (workers that join later load
    lazily in their first chunk); a failure names the worker and stops the build before any
    chunk runs."""
    workers = sorted(client.scheduler_info()["workers"])
    futures = [
        client.submit(warm_worker, spec, locations, workers=[w], allow_other_workers=False, pure=False,
                      key=f"warm-{i}-{os.getpid()}")
        for i, w in enumerate(workers)
    ]
    for w, fut in zip(workers, futures, strict=True):
        try:
            fut.result()
        except Exception as exc:
            raise BuildError(
                f"Dask worker {w} cannot load the build's inputs ({format_exception(exc)}); every worker "
                f"must see --dataroot {spec.dataroot}, the rules and the output directory at the same paths"
            ) from None


# ----------------------------------------------------------------------------- heartbeat workaround


def _drop_heartbeat_error(record) -> bool:
    """logging filter: False for the worker's "Failed to communicate with scheduler during
    heartbeat" record."""
    return not record.getMessage().startswith("Failed to communicate with scheduler during heartbeat")


def _install_heartbeat_filter() -> None:
    import logging

    logging.getLogger("distributed.worker").addFilter(_drop_heartbeat_error)


def _quiet_shutdown(client) -> None:
    """Before our own LocalCluster closes: a worker whose heartbeat races the scheduler's close
    logs a benign ERROR with a traceback (dask/distributed#7105; seen in 3 of about 100 closes on
    the 2-core machine, all under load). Filter exactly that record on the workers; nothing else is silenced. A
    worker already gone cannot log it, so a failed call changes nothing and is not an error."""
    import contextlib

    from distributed.comm.core import CommClosedError

    with contextlib.suppress(CommClosedError, OSError, TimeoutError):
        client.run(_install_heartbeat_filter)
