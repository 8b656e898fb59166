"""mfm's orchestration: catalog, Zarr store, Dask scheduling, I/O and the ``mfm`` CLI.

Everything that touches files, stores or schedulers lives here; the method
itself is in ``stages`` (pure array functions)."""
__version__ = "0.1.0"
