"""Running a build's task graph on a Dask scheduler, with a progress display.

Kinds: ``synchronous`` | ``threads`` | ``processes`` (Dask's local schedulers),
``distributed`` (a ``distributed.LocalCluster``: one single-threaded worker
process per core, BLAS/OpenMP pinned to one thread) or ``tcp://HOST:PORT`` (an
existing Dask cluster)."""
import asyncio
import os
import sys
import time
from contextlib import suppress

from stages.errors import InputError

# one BLAS/OpenMP thread per worker process: the parallelism is across scans
PIN_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "NUMEXPR_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1"}
LOCAL = ("synchronous", "threads", "processes")
CLOSE_TIMEOUT = 120.0   # seconds to close a local cluster (a loaded machine is slow)


class _Lines:
    """The text stream tqdm writes to off a terminal: each of its refreshes
    (``\\r`` + meter) becomes one plain line, so CI logs stay readable."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text):
        text = text.replace("\r", "").strip()
        if text:
            print(text, file=self.stream, flush=True)

    def flush(self):
        self.stream.flush()


class Progress:
    """Progress of ``total`` items through tqdm: a bar on a terminal, a plain
    line every 10% otherwise (``label: i/n unit (p%) [elapsed<remaining, rate]``),
    nothing when ``enabled is False``.

    ``enabled``: None = decide by the stream (bar on a TTY, lines otherwise),
    True = lines even off a terminal, False = silent. ``stream``: default stderr."""

    LINE_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit}s ({percentage:.0f}%) [{elapsed}<{remaining}, {rate_fmt}]"

    def __init__(self, total, label="mfm build", enabled=None, stream=None, unit="task"):
        from tqdm import tqdm  # lazy: tqdm (0.1 s), only progress bars

        self.total, self.label, self.unit = total, label, unit
        self.stream = stream or sys.stderr
        self.enabled = enabled is not False
        self.tty = bool(enabled is None and getattr(self.stream, "isatty", lambda: False)())
        if not self.enabled:
            self.bar = tqdm(total=total, disable=True)
        elif self.tty:
            self.bar = tqdm(total=total, desc=label, unit=unit, file=self.stream,
                            dynamic_ncols=True)
        else:   # a line at the start, then every 10% of the items, and at the end
            self.bar = tqdm(total=total, desc=label, unit=unit, file=_Lines(self.stream),
                            bar_format=self.LINE_FORMAT, mininterval=0, maxinterval=float("inf"),
                            miniters=max(1, total // 10), leave=False, ascii=True)

    @property
    def n(self):
        return self.bar.n

    def update(self, k=1):
        self.bar.update(k)
        if not self.tty and self.enabled and self.bar.n >= self.total \
                and self.bar.last_print_n < self.bar.n:
            self.bar.refresh()          # the last line off a terminal: i == n

    def close(self):
        self.bar.close()


def default_workers():
    """Number of worker processes by default: one per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def close_local_cluster(client, cluster, timeout=CLOSE_TIMEOUT):
    """Close a ``LocalCluster`` and its client, workers before the scheduler.

    Order: the client; then the workers, each stopped by its nanny and given time
    to finish closing (``LocalCluster.close`` gives them 4 s, then kills them:
    ``WARNING ... Worker process still alive after 4.0 seconds, killing`` on a
    loaded machine, and a worker that outlives that goes on heartbeating a closed
    scheduler); then the cluster (what is left of it, and the scheduler).
    ``timeout`` (seconds) bounds the whole. A heartbeat in flight while a worker
    closes is silenced in the worker itself (:mod:`pipeline.workerlog`)."""
    deadline = time.monotonic() + timeout
    left = lambda: max(1.0, deadline - time.monotonic())          # noqa: E731
    if client is not None:
        with suppress(Exception):
            client.close(timeout=left())

    async def close_workers(wait):
        await asyncio.gather(*(w.close(timeout=wait) for w in list(cluster.workers.values())),
                             return_exceptions=True)

    with suppress(Exception):
        wait = left()
        cluster.sync(close_workers, wait / 2, callback_timeout=wait)
    with suppress(Exception):
        cluster.close(timeout=left())


class Runner:
    """Context manager that owns (or borrows) a scheduler and runs task graphs.

    ``run(tasks)`` takes ``{key: Delayed}`` and returns ``{key: result}``; a task
    that raised (e.g. its worker died) gives ``{"status": "failed", "reason":
    "worker_crashed" | "exception", "error": exc}``."""

    def __init__(self, kind="distributed", workers=None, client=None, echo=print,
                 progress=None):
        if client is None and kind not in LOCAL + ("distributed",) and \
                not str(kind).startswith("tcp://"):
            raise InputError(f"unknown scheduler {kind!r} (synchronous, threads, processes, "
                             "distributed or tcp://HOST:PORT)")
        self.kind, self.workers, self.echo, self.progress = kind, workers, echo, progress
        self.client, self._cluster, self._own_client = client, None, False

    def __enter__(self):
        if self.client is not None or self.kind in LOCAL:
            return self
        from distributed import Client, LocalCluster  # lazy: distributed, only a build's cluster

        from .workerlog import QuietWorkerClose, quiet_dask_logs  # lazy: imports distributed

        # two performance notes of distributed, in this process (it runs the local
        # cluster's scheduler); here, not at `mfm build`'s start: a build with nothing to
        # run never imports distributed
        quiet_dask_logs()

        if self.kind == "distributed":
            import dask  # lazy: dask, only a build's task graph

            n = self.workers or default_workers()
            # distributed's nanny sets MALLOC_TRIM_THRESHOLD_ (64 KiB) in its workers;
            # setting it turns off glibc's dynamic mmap threshold, so every array above
            # 128 KiB is mapped and unmapped afresh: page faults, 0.7 s of system time per
            # scan in a build. The workers keep glibc's defaults instead (results equal).
            spawn = {k: v for k, v in
                     (dask.config.get("distributed.nanny.pre-spawn-environ") or {}).items()
                     if k != "MALLOC_TRIM_THRESHOLD_"}
            with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn}):
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1,
                                             processes=True, dashboard_address=":0",
                                             env=dict(PIN_ENV))
            self.client, self._own_client = Client(self._cluster), True
            self.client.register_plugin(QuietWorkerClose())
            self.echo(f"mfm build: local Dask cluster, {n} worker process(es) x 1 thread; "
                      f"dashboard {self.client.dashboard_link}")
        else:
            try:
                self.client = Client(self.kind, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot connect to the Dask scheduler {self.kind}: "
                                 f"{type(exc).__name__}: {exc}")
            self._own_client = True
            n = len(self.client.scheduler_info().get("workers", {}))
            self.echo(f"mfm build: Dask cluster {self.kind}, {n} worker(s); dashboard "
                      f"{self.client.dashboard_link}")
        return self

    def __exit__(self, *exc):
        client, cluster = (self.client if self._own_client else None), self._cluster
        self._cluster, self._own_client = None, False
        if cluster is not None:
            close_local_cluster(client, cluster)
        elif client is not None:
            with suppress(Exception):
                client.close()
        return False

    def run(self, tasks):
        keys = list(tasks)
        bar = Progress(len(keys), enabled=self.progress)
        try:
            if self.client is not None:
                return self._run_distributed(tasks, keys, bar)
            return self._run_local(tasks, keys, bar)
        finally:
            bar.close()

    def _run_distributed(self, tasks, keys, bar):
        from distributed import as_completed  # lazy: distributed, only a build's cluster

        futures = self.client.compute([tasks[k] for k in keys])
        index = {f.key: k for f, k in zip(futures, keys)}
        out = {}
        for fut in as_completed(futures):
            k = index[fut.key]
            if fut.status == "finished":
                out[k] = fut.result()
            else:
                exc = fut.exception()
                reason = "worker_crashed" if type(exc).__name__ == "KilledWorker" else "exception"
                out[k] = {"status": "failed", "reason": reason, "error": exc,
                          "seconds": 0.0, "output_hash": None}
            bar.update()
        return out

    def _run_local(self, tasks, keys, bar):
        import dask  # lazy: dask, only a build's task graph
        from dask.callbacks import Callback  # lazy: dask, as above

        names = {tasks[k].key for k in keys}

        class _Count(Callback):
            def _posttask(self, key, result, dsk, state, worker_id):
                if key in names:
                    bar.update()

        from threadpoolctl import threadpool_limits  # lazy: threadpoolctl, only running tasks

        saved = {k: os.environ.get(k) for k in PIN_ENV}
        if self.kind == "processes":
            os.environ.update(PIN_ENV)
        try:
            kw = {"num_workers": self.workers} if self.workers and self.kind != "synchronous" \
                else {}
            # one BLAS thread here too: the same bits whatever the scheduler
            with _Count(), threadpool_limits(limits=1):
                values = dask.compute(*[tasks[k] for k in keys], scheduler=self.kind, **kw)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return dict(zip(keys, values))
