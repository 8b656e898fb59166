# mfm catalog: the named datasets and parameters of a build (Kedro-style).
# Relative paths are relative to this file's folder. Every stage parameter has
# the same default here as in `mfm register --help`.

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

reference: builtin     # the shipped ICT narrow-face template (6706 vertices, 68 landmarks)

store: store/mfm.zarr  # Zarr v3 store: local path or fsspec URL (s3://bucket/path, memory://...)

scheduler:
  kind: distributed    # synchronous | threads | processes | distributed | tcp://HOST:PORT
  workers: null        # null = one worker process per core

stages:
  cleanup: {}
  landmarks: {}
  warp: {}
  resample: {}

model:
  components: 5        # c, principal components per region
  rank: 64             # r, rank kept by the incremental SVD summaries (r >> c)
  chunk: 32            # scans per leaf of the Dask tree reduction

quality: {}
