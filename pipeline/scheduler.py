"""Running a build's task graph on a Dask scheduler, with a progress display.

Kinds: ``synchronous`` | ``threads`` | ``processes`` (Dask's local schedulers),
``distributed`` (a ``distributed.LocalCluster``: one single-threaded worker
process per core, BLAS/OpenMP pinned to one thread) or ``tcp://HOST:PORT`` (an
existing Dask cluster)."""
import os
import sys
import time

from stages.errors import InputError

# one BLAS/OpenMP thread per worker process: the parallelism is across scans
PIN_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "NUMEXPR_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1"}
LOCAL = ("synchronous", "threads", "processes")


class Progress:
    """A tqdm bar on a terminal, plain ``label: i/n`` lines (every 10%) otherwise."""

    def __init__(self, total, label="mfm build", enabled=None, stream=None, unit="task"):
        self.total, self.label, self.n, self.unit = total, label, 0, unit
        self.stream = stream or sys.stderr
        self.enabled = enabled is not False
        self.tty = bool(enabled is None and getattr(self.stream, "isatty", lambda: False)())
        self.bar = None
        self.t0 = time.perf_counter()
        self._next = 0
        if self.enabled and self.tty:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=label, unit=unit, file=self.stream,
                            dynamic_ncols=True)

    def update(self, k=1):
        self.n += k
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(k)
        elif self.n >= self._next or self.n == self.total:
            step = max(1, self.total // 10)
            self._next = (self.n // step + 1) * step
            print(f"{self.label}: {self.n}/{self.total} {self.unit}s "
                  f"({100 * self.n / max(1, self.total):.0f}%) "
                  f"{time.perf_counter() - self.t0:.1f} s", file=self.stream, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def default_workers():
    """Number of worker processes by default: one per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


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
        self.client, self._own = client, []

    def __enter__(self):
        if self.client is not None or self.kind in LOCAL:
            return self
        from distributed import Client, LocalCluster

        if self.kind == "distributed":
            n = self.workers or default_workers()
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", env=dict(PIN_ENV))
            self._own.append(cluster)
            self.client = Client(cluster)
            self._own.insert(0, self.client)
            self.echo(f"mfm build: local Dask cluster, {n} worker process(es) x 1 thread; "
                      f"dashboard {self.client.dashboard_link}")
        else:
            try:
                self.client = Client(self.kind, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot connect to the Dask scheduler {self.kind}: "
                                 f"{type(exc).__name__}: {exc}")
            self._own.append(self.client)
            n = len(self.client.scheduler_info().get("workers", {}))
            self.echo(f"mfm build: Dask cluster {self.kind}, {n} worker(s); dashboard "
                      f"{self.client.dashboard_link}")
        return self

    def __exit__(self, *exc):
        for obj in self._own:
            try:
                obj.close()
            except Exception:
                pass
        self._own.clear()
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
        from distributed import as_completed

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
        import dask
        from dask.callbacks import Callback

        names = {tasks[k].key for k in keys}

        class _Count(Callback):
            def _posttask(self, key, result, dsk, state, worker_id):
                if key in names:
                    bar.update()

        from threadpoolctl import threadpool_limits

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
