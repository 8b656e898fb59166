"""Exceptions of mfm. Every user-facing failure is an ``MfmError`` whose message
is one clear line; the CLI prints it and exits with status 2."""


class MfmError(Exception):
    """Base class of mfm's expected, user-facing errors (one-line message)."""


class InputError(MfmError):
    """Bad arguments, catalog or store (not tied to one scan)."""


class ScanError(MfmError):
    """A scan that cannot go through a stage.

    Parameters
    ----------
    stage : str
        Stage name: ``read``, ``cleanup``, ``landmarks``, ``warp``, ``resample``,
        ``model``, ...
    reason : str
        Short machine-readable code, e.g. ``empty``, ``truncated``, ``nan``,
        ``no_faces``, ``not_a_face``, ``units``, ``too_little_data``,
        ``duplicate_id``.
    message : str
        One human-readable line.
    scan : str, optional
        Scan id; stages do not know it, the pipeline fills it in (``with_scan``).
    """

    def __init__(self, stage, reason, message, scan=None):
        self.stage, self.reason, self.message, self.scan = stage, reason, message, scan
        super().__init__(str(self))

    def __str__(self):
        who = f"scan {self.scan!r}: " if self.scan else ""
        return f"{who}{self.stage}: {self.message} [{self.reason}]"

    def with_scan(self, scan):
        """A copy of this error naming ``scan``."""
        return ScanError(self.stage, self.reason, self.message, scan)

    def __reduce__(self):  # picklable across Dask workers
        return (ScanError, (self.stage, self.reason, self.message, self.scan))
