"""The parameters and the result of :func:`stages.registration.landmarks.find_landmarks`."""
from dataclasses import dataclass

import numpy as np

from stages.params import StageParams


@dataclass(frozen=True)
class LandmarkParams(StageParams):
    """Tunables of :func:`stages.registration.landmarks.find_landmarks` (DESIGN.md §2.2).

    Lengths are in mm, angles in degrees. The start-pose search (stage 0) tries
    rolls x pitches x yaws of the reference about the scan's view direction,
    scores translations on a distance field, refines the best starts by batched
    ICP and ranks them; stages 1-2 (similarity, affine) run from the best start
    (next ones on an implausible fit); stage 3 fits a local affine per landmark
    patch and blends each with its neighbours'.

    Attributes
    ----------
    init_rolls : int
        Number of rolls of the reference about the scan's view direction tried by
        the start search, evenly spaced round the full turn (used when the scan is
        not elongated enough for the PCA rolls, see ``pca_min_elongation``).
    pca_min_elongation : float
        Elongation of the scan across the view (ratio of the RMS extents along
        its longest and shortest axes) from which only the PCA rolls are tried:
        the reference's vertical axis along the scan's longest axis, both ways up
        (dimensionless).
    pca_roll_spread : float
        Roll offset either side of each PCA roll that is tried too (degrees;
        6 rolls in all).
    init_yaws : tuple of float
        Turns of the face about its vertical axis tried for every roll (degrees).
    init_pitches : tuple of float
        Tilts of the face about its horizontal axis tried for every roll and yaw
        (degrees).
    turned_search : bool
        When the answer of the start search and global fits has a two-sided score
        below ``turned_score`` or none is plausible, search again with
        ``turned_yaws`` x ``turned_pitches`` and ``turned_keep`` starts (a face
        turned up to 60 degrees from the scanner) and keep the better answer.
    turned_score : float
        Two-sided score below which the turned-face search runs (0-1; right fits
        of realistic scans score 0.05-0.43, median 0.35; fits on the cheek of a
        turned head 0.03-0.12).
    turned_yaws : tuple of float
        The turned-face search's yaws (degrees).
    turned_pitches : tuple of float
        The turned-face search's pitches (degrees).
    turned_keep : int
        The turned-face search's ``coarse_keep``.
    both_orientations : bool
        Try both orientations of the scan's normals when the sign is ambiguous
        (see ``orientation_margin``); otherwise only the outward one.
    orientation_margin : float
        The normals count as ambiguous when the mean offset of the scan's vertices
        from their centroid along their normals is below this fraction of the
        scan's RMS radius (dimensionless).
    voxel : float
        Voxel size of the scan's chessboard distance field on which start
        translations are scored (mm).
    coarse_cap : int
        Truncation of that distance field: a farther reference point scores this
        many voxels.
    coarse_points : int
        Number of reference points scored on the distance field per start
        rotation and translation.
    grid_step : float
        Step of the grid of start translations across the view direction (mm).
    grid_extent : float
        Half-width of the grid of start translations around the centroid guess (mm).
    depth_offsets : tuple of float
        Offsets along the view direction tried around the depth guess (mm).
    depth_quantile : float
        Quantile of depth along the view that the depth guess lines up between
        scan and reference (0-1).
    coarse_keep : int
        Number of start poses (best distance-field scores, spread evenly over the
        rolls) that go on to the start search's batched ICP.
    init_points : int
        Number of reference points in the start search's batched ICP.
    init_iterations : int
        ICP steps of the start search.
    init_halving : bool
        Successive halving in the start search: all starts for half of
        ``init_iterations``, the better half for the rest.
    init_keep : int
        Number of best starts per direction group (3 neighbouring rolls) that are
        refined and ranked.
    refine_points : int
        Number of reference points in the refinement and the ranking of the best
        starts.
    refine_iterations : int
        Rigid ICP steps on the coarse target, then as many similarity steps on the
        whole scan, in the refinement of the best starts.
    init_max_distance : float
        Farthest match accepted in the start search's ICP (mm).
    init_scale : bool
        Let the start search fit a scale too (clamped to ``init_scale_range``);
        False: rigid.
    init_stride : int
        The start search matches against every ``init_stride``-th scan vertex (a
        coarse target).
    init_eps : float
        Approximation of the start search's nearest vertices: within
        1 + ``init_eps`` times the nearest distance (0 = exact).
    refine_eps : float
        The same approximation for the first (coarse-target) half of the
        refinement of the best starts; its second half, on the whole scan, is exact.
    rank_two_sided : bool
        Rank starts by the reference inlier fraction times the fraction of the scan
        under the moved reference that it explains (a face shrunk onto a forehead
        fits one way only); False: the reference side alone.
    free_space_mm : float
        A moved reference point facing the scanner more than this far in front of
        the scan surface along the line of sight lies in the scanner's free space
        (mm).
    free_space_weight : float
        Each global-sample point in free space counts as this many misfits in the
        two-sided score that chooses among plausible fits (0 = off): a face
        shrunk onto a cheek or slid onto the forehead floats its nose or brows
        where the scanner saw through.
    rank_stride : int
        Every ``rank_stride``-th scan vertex is used for the scan side of the ranking.
    rank_footprint : float
        A scan point lies under the moved reference when its nearest reference
        vertex is an interior one within this distance (mm).
    init_point_weight : float
        Weight of a point-to-point term in the start search's ICP, which lets
        far-off starts slide along the surface (0 = point-to-plane only).
    init_scale_range : tuple of float
        Bounds (lo, hi) of the start search's scale when ``init_scale`` is on.
    global_points : int
        Number of reference points sampled for the rigid stage; the start search,
        refinement and distance-field subsets are drawn from them.
    inner_fraction : float
        Fraction of ``global_points`` drawn from the inner face (within
        ``inner_radius`` of the inner-51 landmarks), 0-1.
    rank_on_inner : bool
        Score and rank the start poses on inner-face points only.
    inner_radius : float
        A reference vertex within this distance of an inner-51 landmark (eyes,
        nose, mouth) belongs to the inner face (mm).
    rigid_model : str
        Transform model of stage 1, ``similarity`` (rotation, translation, one
        scale) or ``rigid`` (see :func:`stages.geometry.icp.icp`).
    rigid_iterations : int
        Largest number of ICP steps of stage 1 (rigid/similarity).
    affine_iterations : int
        Largest number of ICP steps of stage 2 (global affine).
    affine_regularization : float
        Tikhonov weight that holds the global affine towards T_r (see
        :func:`stages.geometry.icp.solve_affine`; dimensionless).
    affine_point_weight : float
        Weight of the point-to-point term of the affine stage, which keeps it from
        collapsing along the surface (dimensionless).
    tol : float
        An ICP stage stops when no point moves more than this in one step (mm).
    k_median : float
        A match farther than this multiple of the median match distance (at least
        ``min_cutoff``) is rejected (dimensionless).
    min_cutoff : float
        Smallest distance cutoff of the ``k_median`` rejection (mm).
    max_distance : float
        Farthest match of the global stages and of the similarity refinement of
        the starts (mm).
    max_angle : float
        Matches whose normals differ by more than this are rejected (degrees).
    trim : float
        Fraction of the smallest match distances averaged into the rigid stage's
        trimmed residual (0-1; reported by :func:`stages.geometry.icp.icp`, not a fit weight).
    patch_radius : float
        Radius of a landmark's patch: the reference vertices within it, along the
        surface when ``patch_metric`` is ``geodesic`` (mm).
    pre_patch_radii : tuple of float
        Radii of coarser local passes run before the one at ``patch_radius`` (mm;
        empty: none).
    coverage_power : float
        Patches with little data are held closer to their start: the local
        regularisation is divided by coverage**``coverage_power`` (0 = off).
    patch_points : int
        Largest number of points per patch (smaller patches are topped up with
        repeats to equal sizes, for batched solves).
    local_iterations : int
        ICP steps of the local stage.
    local_regularization : float
        Tikhonov weight that holds each local affine towards the global transform
        (see :func:`stages.geometry.icp.solve_affine`; dimensionless).
    local_point_weight : float
        Weight of a point-to-point term in the local stage (0 = point-to-plane only).
    local_normal_weight : float
        Weight kappa of the normals in the local stage's correspondence search: a
        patch point pairs with the scan vertex nearest in (position, kappa x unit
        normal), so that on curved parts (lids, brow ridge, lips) it pairs with scan
        points of the same orientation and the patch slides less along the surface
        (mm per unit of normal difference; 0 = the nearest vertex in space).
    local_max_distance : float
        Farthest match accepted in the local stage (mm).
    local_k_median : float
        Multiple of the median match distance beyond which a match inside a patch is
        rejected (0 = off: a lower lip that moved 12 mm with the jaw would be
        rejected as an outlier).
    local_max_shift : float
        A local fit that moves its landmark farther than this from its start is
        dropped (mm).
    residual_cap : float
        Truncation of the patch residuals, an unmatched point counting as the cap;
        it also scales the confidence (mm).
    face_inlier_distance : float
        A reference point matched within this distance is an inlier, for the
        plausibility checks, the start ranking and the confidence (mm).
    min_inlier_fraction : float
        Fewest reference inliers (fraction of the global sample) after the affine
        stage; below it the scan fails (``too_little_data`` or ``not_a_face``, see
        ``min_side_fraction``).
    min_side_fraction : float
        When too few reference points fit, the scan is a part of a face
        (``too_little_data``) if the reference explains at least this fraction of
        the scan under it, else ``not_a_face`` (0-1).
    max_rms : float
        Largest RMS point-to-plane residual of the inliers after the affine stage;
        above it the fit is ``not_a_face`` (mm).
    scale_range : tuple of float
        Bounds (lo, hi) of the similarity scale, reference to scan; a fit that ends
        at a bound is rejected as ``not_a_face``.
    max_stretch : float
        Largest ratio of the global affine's largest to smallest singular value;
        above it the fit is ``not_a_face``.
    min_vertices : int
        Fewest scan vertices (in a triangle) to register; fewer: ``too_little_data``.
    size_ratio_range : tuple of float
        Plausible range (lo, hi) of the scan's RMS radius over the reference's;
        outside it the scan fails with ``units``.
    max_restarts : int
        Number of next-best starts tried when the fit from the best-ranked start
        is implausible.
    restart_best : bool
        Fit from all 1 + ``max_restarts`` starts and keep the plausible fit with
        the most inliers (instead of the first plausible one).
    doubt_score : float
        Two-sided score (reference inlier fraction x fraction of the scan under the
        fitted reference that it explains) below which the first plausible fit is
        doubted: then every start of the start search is refined and ranked, the
        ``wide_restarts`` best not yet tried are fitted too, and the plausible fit
        with the highest two-sided score is kept (0-1; 0 = only when every start
        failed).
    wide_restarts : int
        Number of further starts fitted when the first answer is doubted, or when
        every start failed implausibly (none with a ``too_little_data`` verdict);
        0 = off.
    same_start_mm : float
        Of those, a start whose refined pose lies within this mean distance (over
        the reference's global sample, mm) of a start already fitted on the same
        target is not fitted again: it repeats that fit (0 = fit every one).
    blend_sigma : float
        Width of the Gaussian (in reference distance between landmarks) with which
        each landmark's local affine is averaged with its neighbours', weighted by
        patch support, so landmarks in holes follow well-supported ones (mm; 0 = off).
    patch_metric : str
        How patch radii and blending distances are measured: ``geodesic`` (along
        the reference surface, not across the eye and mouth openings) or
        ``euclidean`` (in space).
    jaw_base : str
        Start of the jawline patches, ``rigid`` (T_r: the affine, fitted on the
        inner face, extrapolates badly there) or ``affine`` (T_a T_r, like the
        others); the local affines stay relative to T_a T_r.
    blend_self : float
        Factor on a landmark's own weight in the blending (dimensionless, > 0).
    affine_inner_fraction : float
        Fraction of the affine stage's points drawn from the inner face, from their
        own random stream (< 0: reuse the global sample).
    affine_points : int
        Number of reference points of the affine stage.
    expression_iterations : int
        Steps of each fit of the expression prior's blendshape weights (stage 2b, a
        reference with blendshapes ``extras["expression_modes"]`` only): closest
        points, then bounded linear least squares for the weights in [0, 1]; the
        local stage starts from the reference deformed by them (0 = the prior off).
    expression_rounds : int
        Fits of the blendshape weights; before each after the first, the affine
        stage runs again on the reference deformed by the last weights (a smile
        biases the affine fitted on the neutral reference).
    expression_regularization : float
        Ridge weight on the blendshape weights, per matched point (mm²).
    expression_shrink : float
        The local stage starts from the reference deformed by the fitted weights
        with every vertex offset d shortened to max(|d| - shrink, 0) (mm): the
        blendshapes also fit some of a neutral face's identity (offsets of 1-2 mm
        round the mouth, which moved its landmarks off), an expression moves the
        mouth corners and lips 5-20 mm (0 = the full deformation).
    expression_point_weight : float
        Weight of a point-to-point term beside the point-to-plane one in the
        expression fit (dimensionless).
    expression_points : int
        Number of reference vertices (from their own random stream, ``seed + 2``)
        on which the blendshape weights are fitted.
    seed : int
        Seed of the random stream from which the reference samples are drawn.
    """

    init_rolls: int = 12
    pca_min_elongation: float = 1.12
    pca_roll_spread: float = 25.0
    init_yaws: tuple = (-45.0, -22.5, 0.0, 22.5, 45.0)
    init_pitches: tuple = (-20.0, 0.0, 20.0)
    turned_search: bool = True
    turned_score: float = 0.15
    turned_yaws: tuple = (-67.5, -45.0, -22.5, 0.0, 22.5, 45.0, 67.5)
    turned_pitches: tuple = (-30.0, 0.0, 30.0)
    turned_keep: int = 72
    both_orientations: bool = True
    orientation_margin: float = 0.01
    voxel: float = 6.0
    coarse_cap: int = 3
    coarse_points: int = 32
    grid_step: float = 24.0
    grid_extent: float = 72.0
    depth_offsets: tuple = (-15.0, 0.0, 15.0)
    depth_quantile: float = 0.9
    coarse_keep: int = 48
    init_points: int = 200
    init_iterations: int = 8
    init_halving: bool = True
    init_keep: int = 4
    refine_points: int = 300
    refine_iterations: int = 8
    init_max_distance: float = 40.0
    init_scale: bool = False
    init_stride: int = 3
    init_eps: float = 0.5
    refine_eps: float = 0.0
    rank_two_sided: bool = True
    free_space_mm: float = 5.0
    free_space_weight: float = 3.0
    rank_stride: int = 8
    rank_footprint: float = 8.0
    init_point_weight: float = 0.0
    init_scale_range: tuple = (0.8, 1.25)
    global_points: int = 800
    inner_fraction: float = 0.4
    rank_on_inner: bool = False
    inner_radius: float = 20.0
    rigid_model: str = "similarity"
    rigid_iterations: int = 15
    affine_iterations: int = 10
    affine_regularization: float = 0.01
    affine_point_weight: float = 0.1
    tol: float = 0.05
    k_median: float = 3.0
    min_cutoff: float = 1.5
    max_distance: float = 20.0
    max_angle: float = 45.0
    trim: float = 0.8
    patch_radius: float = 20.0
    pre_patch_radii: tuple = ()
    coverage_power: float = 0.0
    patch_points: int = 150
    local_iterations: int = 6
    local_regularization: float = 0.005
    local_point_weight: float = 0.0
    local_normal_weight: float = 3.0
    local_max_distance: float = 10.0
    local_k_median: float = 0.0
    local_max_shift: float = 15.0
    residual_cap: float = 3.0
    face_inlier_distance: float = 2.5
    min_inlier_fraction: float = 0.2
    min_side_fraction: float = 0.33
    max_rms: float = 1.5
    scale_range: tuple = (0.7, 1.45)
    max_stretch: float = 1.6
    min_vertices: int = 500
    size_ratio_range: tuple = (0.2, 4.0)
    max_restarts: int = 2
    restart_best: bool = False
    doubt_score: float = 0.3
    wide_restarts: int = 4
    same_start_mm: float = 2.0
    blend_sigma: float = 10.0
    patch_metric: str = "geodesic"
    jaw_base: str = "rigid"
    blend_self: float = 1.0
    affine_inner_fraction: float = 1.0
    affine_points: int = 1000
    expression_iterations: int = 4
    expression_rounds: int = 2
    expression_regularization: float = 0.1
    expression_shrink: float = 1.5
    expression_point_weight: float = 0.0
    expression_points: int = 1500
    seed: int = 0

    _TUPLES = ("init_yaws", "init_pitches", "turned_yaws", "turned_pitches", "depth_offsets",
               "scale_range", "pre_patch_radii", "init_scale_range", "size_ratio_range")
    _POSITIVE = ("voxel", "rank_footprint", "free_space_mm", "grid_step", "grid_extent",
                 "init_max_distance", "max_distance", "min_cutoff", "k_median", "tol", "patch_radius",
                 "local_max_distance", "local_max_shift", "residual_cap",
                 "face_inlier_distance", "max_rms", "max_stretch")
    _COUNTS = ("init_rolls", "coarse_points", "coarse_keep", "turned_keep", "init_points",
               "init_keep", "refine_points", "global_points", "patch_points", "coarse_cap", "affine_points",
               "init_stride", "rank_stride", "expression_points",
               "expression_rounds")

    def __post_init__(self):
        for name in self._TUPLES:
            val = getattr(self, name)
            try:
                val = tuple(float(x) for x in val)
            except TypeError:
                raise ValueError(f"LandmarkParams.{name} must be a sequence of numbers, "
                                 f"got {val!r}") from None
            object.__setattr__(self, name, val)
        for name in self._POSITIVE:
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val > 0):
                raise ValueError(f"LandmarkParams.{name} must be a number > 0, got {val!r}")
        for name in self._COUNTS:
            val = getattr(self, name)
            if isinstance(val, bool) or int(val) != val or val < 1:
                raise ValueError(f"LandmarkParams.{name} must be an integer >= 1, got {val!r}")
        for name in ("init_iterations", "refine_iterations", "rigid_iterations",
                     "affine_iterations", "local_iterations", "expression_iterations"):
            val = getattr(self, name)
            if isinstance(val, bool) or int(val) != val or not 0 <= val <= 1000:
                raise ValueError(f"LandmarkParams.{name} must be an integer in [0, 1000], "
                                 f"got {val!r}")
        for name in ("local_regularization", "local_point_weight", "local_normal_weight",
                     "affine_regularization",
                     "affine_point_weight", "local_k_median", "init_eps", "refine_eps",
                     "expression_regularization", "expression_point_weight",
                     "expression_shrink"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LandmarkParams.{name} must be >= 0")
        if not (np.isfinite(self.blend_sigma) and self.blend_sigma >= 0):
            raise ValueError(f"LandmarkParams.blend_sigma must be >= 0, got {self.blend_sigma!r}")
        if self.jaw_base not in ("rigid", "affine"):
            raise ValueError("LandmarkParams.jaw_base must be 'rigid' or 'affine', "
                             f"got {self.jaw_base!r}")
        if self.patch_metric not in ("geodesic", "euclidean"):
            raise ValueError("LandmarkParams.patch_metric must be 'geodesic' or 'euclidean', "
                             f"got {self.patch_metric!r}")
        if not (np.isfinite(self.blend_self) and self.blend_self > 0):
            raise ValueError(f"LandmarkParams.blend_self must be > 0, got {self.blend_self!r}")
        if not self.affine_inner_fraction <= 1:
            raise ValueError("LandmarkParams.affine_inner_fraction must be <= 1 (< 0: off)")
        if isinstance(self.wide_restarts, bool) or int(self.wide_restarts) != self.wide_restarts \
                or self.wide_restarts < 0:
            raise ValueError("LandmarkParams.wide_restarts must be an integer >= 0, "
                             f"got {self.wide_restarts!r}")
        if not (isinstance(self.free_space_weight, (int, float))
                and np.isfinite(self.free_space_weight) and self.free_space_weight >= 0):
            raise ValueError("LandmarkParams.free_space_weight must be a number >= 0, "
                             f"got {self.free_space_weight!r}")
        if not (np.isfinite(self.same_start_mm) and self.same_start_mm >= 0):
            raise ValueError(f"LandmarkParams.same_start_mm must be >= 0, got {self.same_start_mm!r}")
        for name in ("trim", "min_inlier_fraction", "inner_fraction", "min_side_fraction",
                     "doubt_score", "turned_score"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"LandmarkParams.{name} must be in [0, 1]")
        for name in ("scale_range", "size_ratio_range"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or not 0 < lo_hi[0] < lo_hi[1]:
                raise ValueError(f"LandmarkParams.{name} must be (lo, hi) with 0 < lo < hi")


@dataclass(frozen=True, eq=False)
class LandmarkResult:
    """Landmarks found on a scan.

    Attributes
    ----------
    landmarks : (68, 3) float
        q_i in the scan frame, mm.
    residual : (68,) float
        RMS point-to-plane residual of each landmark's patch after its (blended)
        local fit (truncated at ``residual_cap``), mm.
    confidence : (68,) float in [0, 1]
        Patch inlier fraction x (1 - residual / residual_cap).
    rigid : (4, 4) float
        T_r (similarity), reference -> scan.
    affine : (4, 4) float
        T_a, so that ``affine @ rigid`` is the global affine.
    local : (68, 4, 4) float
        T_a,i (after blending with the neighbours' when ``blend_sigma`` > 0;
        otherwise, where the local fit was rejected, its start: identity, or
        T_r (T_a T_r)^-1 for the jawline with ``jaw_base`` ``rigid``).
    local_used : (68,) bool
        Whether the landmark's own local fit was kept.
    rms : float
        RMS point-to-plane residual of the global inliers after affine ICP, mm.
    inlier_fraction : float
        Fraction of reference sample points matched within ``face_inlier_distance``.
    inner_inlier_fraction : float
        The same over the inner face (eyes, nose, mouth; ``inner_radius``).
    scale : float
        Scale of T_r.
    n_iterations : dict
        Iterations per stage.
    free_space_fraction : float
        Fraction of the global sample moved by T_a T_r lying in the scanner's
        free space (``free_space_mm`` in front of the scan surface).
    expression_weights : tuple of float
        The blendshape weights of the expression prior (one per mode of the
        reference's ``extras["expression_modes"]``; empty without them), 0-1.
    reference_landmarks : (68, 3) float or None
        The p_i of ``q_i = T_a,i T_a T_r p_i`` when the expression prior ran: the
        landmarks of the deformed reference (mm); None: the reference's own.
    """

    landmarks: np.ndarray
    residual: np.ndarray
    confidence: np.ndarray
    rigid: np.ndarray
    affine: np.ndarray
    local: np.ndarray
    local_used: np.ndarray
    rms: float
    inlier_fraction: float
    inner_inlier_fraction: float
    scale: float
    n_iterations: dict
    free_space_fraction: float = 0.0
    expression_weights: tuple = ()
    reference_landmarks: np.ndarray = None
