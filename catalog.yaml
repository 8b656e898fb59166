# mfm catalog: the named datasets of a build (Kedro-style) and the parameters that
# differ from their defaults. Relative paths are relative to this file's folder.
# Every parameter and its default: docs/parameters.md (or `mfm register --help`);
# `mfm init FOLDER` writes a catalog like this one for a folder of your own scans.

database:
  # folder or glob of raw scans (PLY, OBJ, STL, OFF, GLB); a scan's id is its file stem
  scans: data/default/scans/*.ply
  # optional ground truth (synthetic databases): <truth>/<scan_id>.npz
  truth: data/default/truth
  units: mm            # units of the scan files: mm | cm | m
  # when `scans` matches nothing and this is set, `mfm build` first writes a
  # synthetic database there with data_synth
  synthesize_if_missing:
    out: data/default
    n: 50
    profile: realistic
    seed: 0

reference: builtin     # the shipped ICT narrow-face template (6706 vertices, 68 landmarks),
                       # or a REF.npz of `mfm calibrate` / `mfm reference`

store: store/mfm.zarr  # Zarr v3 store: local path or fsspec URL (s3://bucket/path, memory://...)

scheduler:
  kind: distributed    # synchronous | threads | processes | distributed | tcp://HOST:PORT
  workers: null        # null = one worker process per core

stages: {}
  # the parameters users most often change (uncomment to override the default):
  # cleanup:
  #   size_range_mm: [100.0, 800.0]  # plausible face-scan extent; outside -> `units` failure
  #   max_vertices: 50000            # denser scans register on a decimated working copy
  # resample:
  #   method: paper                  # paper | refined (smooth non-rigid ICP before casting)
  #   max_residual: 1.3              # mm, median |t| above this fails the scan (poor_fit)

model:
  components: 5        # c, principal components per region (the 5x5 parameter matrix)
  # rank: 64           # r, rank kept by the incremental SVD summaries (r >> c)

quality: {}
  # min_coverage: 0.35   # a scan with less of the face found is flagged (kept out of the model)
  # report: report.html  # default: beside the store, store/mfm.report.html
