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

reference: builtin     # the shipped ICT narrow-face template (6706 vertices, 68 landmarks),
                       # or a REF.npz of `mfm calibrate` (same mesh, your landmark convention)

store: store/mfm.zarr  # Zarr v3 store: local path or fsspec URL (s3://bucket/path, memory://...)

scheduler:
  kind: distributed    # synchronous | threads | processes | distributed | tcp://HOST:PORT
  workers: null        # null = one worker process per core

stages:
  cleanup:                   # PyMeshLab + numpy cleanup (DESIGN.md §2.1); holes stay open
    min_component_ratio: 0.1 # drop components smaller than this × the largest one's diameter
    spike_threshold: 0.8     # spike score (distance to the neighbours' plane / ring radius)
    spike_passes: 4
    spike_action: flatten    # flatten (move onto the neighbours' plane) | remove
    mesh_point_clouds: false # true: mesh faceless point clouds by ball pivoting; false: reject
    ball_radius_mm: 0.0      # ball-pivoting radius (0 = automatic)
    size_range_mm: [100.0, 800.0]  # plausible face-scan extent; outside → `units` failure
    min_vertices: 1000
  landmarks:                 # three-stage ICP (DESIGN.md §2.2); every tunable is documented
                             # in stages/registration/landmarks/_params.py (LandmarkParams) and `mfm register --help`
    init_rolls: 12
    pca_min_elongation: 1.12
    pca_roll_spread: 25.0
    init_yaws: [-45.0, -22.5, 0.0, 22.5, 45.0]
    init_pitches: [-20.0, 0.0, 20.0]
    both_orientations: true
    orientation_margin: 0.01
    voxel: 6.0
    coarse_cap: 3
    coarse_points: 32
    grid_step: 24.0
    grid_extent: 72.0
    depth_offsets: [-15.0, 0.0, 15.0]
    depth_quantile: 0.9
    coarse_keep: 48
    init_points: 200
    init_iterations: 8
    init_halving: true
    init_keep: 4
    refine_points: 300
    refine_iterations: 8
    init_max_distance: 40.0
    init_scale: false
    init_stride: 3
    init_eps: 0.5
    refine_eps: 0.0
    init_point_weight: 0.0
    init_scale_range: [0.8, 1.25]
    global_points: 800
    inner_fraction: 0.4
    rank_on_inner: false
    rank_two_sided: true
    rank_stride: 8
    rank_footprint: 8.0
    inner_radius: 20.0
    rigid_model: "similarity"
    rigid_iterations: 15
    affine_iterations: 10
    affine_regularization: 0.01
    affine_point_weight: 0.1
    tol: 0.05
    k_median: 3.0
    min_cutoff: 1.5
    max_distance: 20.0
    max_angle: 45.0
    trim: 0.8
    patch_radius: 20.0
    pre_patch_radii: []
    coverage_power: 0.0
    patch_points: 150
    local_iterations: 6
    local_regularization: 0.005
    local_point_weight: 0.0
    local_normal_weight: 3.0    # local matches: nearest in (position, 3 mm x normal); 0 = in space
    local_max_distance: 10.0
    local_k_median: 0.0
    local_max_shift: 15.0
    residual_cap: 3.0
    face_inlier_distance: 2.5
    min_inlier_fraction: 0.2
    min_side_fraction: 0.33
    max_rms: 1.5
    scale_range: [0.7, 1.45]
    max_stretch: 1.6
    min_vertices: 500
    size_ratio_range: [0.2, 4.0]
    max_restarts: 2
    restart_best: false
    doubt_score: 0.3         # first fit doubted below this two-sided score: every start ranked,
                             # wide_restarts more fitted, the best two-sided fit kept
    wide_restarts: 4
    same_start_mm: 2.0       # of those, a start within this of one already fitted is skipped
    blend_sigma: 10.0
    patch_metric: "geodesic"
    jaw_base: "rigid"
    blend_self: 1.0
    affine_inner_fraction: 1.0
    affine_points: 1000
    seed: 0
  warp:                      # TPS warp (DESIGN.md §2.3)
    lam: 0.0                 # smoothing λ (mm); 0 interpolates the landmarks
    min_confidence: 0.0      # leave out landmarks less confident than this
  resample:                  # normal ray casting (DESIGN.md §2.4)
    t_max: 10.0              # mm, largest |t| along the reference normal
    max_angle: 60.0          # degrees between hit triangle normal and reference normal
    border_distance: 3.0     # mm, rim of a hole/scan: take the closest point (0 = rays only)
    backface_distance: 2.0   # mm, back of a thin sheet (inner eyelid/lip) (0 = off)
    max_residual: 1.3        # mm, median |t| above this fails the scan (poor_fit; 0 = off)
    method: paper            # paper | refined (smooth non-rigid ICP before casting)
    refine_iterations: 4
    refine_nodes: 200
    refine_sigma: 15.0       # mm
    refine_smooth: 0.05
    refine_max_distance: 6.0 # mm

model:
  components: 5        # c, principal components per region
  rank: 64             # r, rank kept by the incremental SVD summaries (r >> c)
  chunk: 32            # scans per leaf of the Dask tree reduction
  procrustes_rounds: 3 # generalised Procrustes rounds (similarity, valid vertices)
  fill_rounds: 2       # PCA passes: 1 = warp fills only, then fills from the model
  beta: 1.0            # mm², prior weight of the model fill (project_partial)
  outlier_p: 1.0e-4    # QC: flag faces whose outlier p-value (chi2-type) is below this
  outlier_max_fraction: 0.1   # ... at most this fraction of the scans, worst first
  qc: true             # LSFM-style QC: flag model outliers and rebuild without them

quality:
  # a registered scan is `flagged` (kept out of the model) when a rule below is broken
  # (stages/qc/quality.py, DESIGN.md §2.6); lengths in mm
  min_coverage: 0.35           # fraction of reference vertices found on the scan ...
  coverage_distance: 2.0       # ... within this distance along their normal
  min_fit_coverage: 0.6        # fraction of reference vertices placed by the global landmark
  fit_coverage_distance: 5.0   # fit within this distance of the scan (needs no resampling)
  max_landmark_median: 2.6     # median per-landmark ICP residual (capped at landmarks.residual_cap)
  max_landmark_worst: 8.0      # worst per-landmark ICP residual (inactive while it is capped at 3)
  max_registration_residual: 2.0   # median |t| of the resampling hits
  max_double_surface: 0.15     # share of normal lines meeting the scan twice (two copies)
  min_scale: 0.75              # size of the registered face / size of the reference
  max_scale: 1.33
  max_cleanup_removed: 0.5     # share of the scan's vertices removed by cleanup
  # report: report.html        # where `mfm build` / `mfm report` write the report
                               # (default: beside the store, store/mfm.report.html)
