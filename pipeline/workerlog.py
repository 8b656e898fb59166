"""What the Dask processes of a build may print: two narrow log filters.

- ``Worker.close`` closes its connections while a heartbeat may still be in
  flight (dask/distributed#7105; more often on a loaded machine): the worker then
  logs ``ERROR - Failed to communicate with scheduler during heartbeat`` with a
  ``CommClosedError`` traceback, which says nothing about the build but reads as
  a crash. :class:`HeartbeatOnClose` drops exactly that record, and only while
  its worker is closing; the same failure on a running worker is kept.
- Performance notes of distributed that a user of mfm can do nothing about (the
  stages are numpy code that holds the GIL for seconds by design):
  ``Event loop was unresponsive in ...`` (``distributed.core``) and ``full
  garbage collections took ...% CPU time`` (``distributed.gc``).
  :func:`quiet_dask_logs` drops those two messages and nothing else; every
  other record of every logger (the nanny's, the scheduler's, mfm's) is kept.

:class:`QuietWorkerClose` installs both in each worker of a cluster mfm starts;
``mfm build`` calls :func:`quiet_dask_logs` in its own process (which runs the
local cluster's scheduler)."""
import logging

from distributed import WorkerPlugin

HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat"
CLOSING = ("closing", "closing_gracefully", "closed")
# logger name -> the beginnings of its messages that are dropped
NOISE = {"distributed.core": ("Event loop was unresponsive in",),
         "distributed.gc": ("full garbage collections took",)}


class HeartbeatOnClose(logging.Filter):
    """Filter of logger ``distributed.worker``: False for a failed heartbeat of
    ``worker`` once it is closing."""

    def __init__(self, worker):
        super().__init__()
        self.worker = worker

    def filter(self, record):
        status = getattr(getattr(self.worker, "status", None), "name", "")
        return not (status in CLOSING and str(record.msg).startswith(HEARTBEAT_FAILED))


class DropMessages(logging.Filter):
    """False for a record whose (unformatted) message starts with one of ``prefixes``."""

    def __init__(self, prefixes):
        super().__init__()
        self.prefixes = tuple(prefixes)

    def filter(self, record):
        return not str(record.msg).startswith(self.prefixes)


def quiet_dask_logs():
    """Install :data:`NOISE`'s filters on their loggers in this process (once)."""
    for name, prefixes in NOISE.items():
        log = logging.getLogger(name)
        if not any(isinstance(f, DropMessages) for f in log.filters):
            log.addFilter(DropMessages(prefixes))


class QuietWorkerClose(WorkerPlugin):
    """Worker plugin (``client.register_plugin(QuietWorkerClose())``): installs
    :class:`HeartbeatOnClose` and :func:`quiet_dask_logs` in every worker."""

    name = "mfm-quiet-worker-close"

    def setup(self, worker):
        logging.getLogger("distributed.worker").addFilter(HeartbeatOnClose(worker))
        quiet_dask_logs()
