"""Logging of the worker processes of the local cluster a build starts.

``Worker.close`` closes its connections while a heartbeat may still be in flight
(dask/distributed#7105; more often on a loaded machine): the worker then logs
``ERROR - Failed to communicate with scheduler during heartbeat`` with a
``CommClosedError`` traceback, which says nothing about the build but reads as a
crash. :class:`QuietWorkerClose` drops exactly that record, and only while its
worker is closing; the same failure on a running worker is kept."""
import logging

from distributed import WorkerPlugin

HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat"
CLOSING = ("closing", "closing_gracefully", "closed")


class HeartbeatOnClose(logging.Filter):
    """Filter of logger ``distributed.worker``: False for a failed heartbeat of
    ``worker`` once it is closing."""

    def __init__(self, worker):
        super().__init__()
        self.worker = worker

    def filter(self, record):
        status = getattr(getattr(self.worker, "status", None), "name", "")
        return not (status in CLOSING and str(record.msg).startswith(HEARTBEAT_FAILED))


class QuietWorkerClose(WorkerPlugin):
    """Worker plugin (``client.register_plugin(QuietWorkerClose())``): installs
    :class:`HeartbeatOnClose` in every worker of the cluster."""

    name = "mfm-quiet-worker-close"

    def setup(self, worker):
        logging.getLogger("distributed.worker").addFilter(HeartbeatOnClose(worker))
