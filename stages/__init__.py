"""Pure array functions of the mfm method (Schneider & Eisert; DESIGN.md §2).

A mesh is ``vertices : (n, 3) float`` (mm) and ``faces : (m, 3) int``.
Functions here do no I/O, use no Dask and keep no global state; inputs are never
mutated. ``stages`` never imports ``pipeline`` or ``data_synth``.

Modules, in method order: ``cleanup``, ``landmarks`` (three-stage ICP, built on
``icp``), ``warp`` (thin-plate spline), ``resample`` (normal ray casting),
``register`` (the four composed), ``regions``, ``procrustes``, ``pca``
(incremental regional PCA, projection, reconstruction), ``applications``
(fit, repair, animate, sample). ``errors`` holds the exceptions.
"""
