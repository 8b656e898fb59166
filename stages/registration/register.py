"""Semantic registration of one scan: cleanup -> landmarks -> warp -> resample
(DESIGN.md §2.1-2.4, paper §2).

:func:`register` is the composition used by ``mfm register`` and the
registration benchmark; the pipeline runs the four stages one by one (its stage
table, ``pipeline/stagetable.py``) with the same parameter objects
(:class:`RegistrationParams`) and the same step after the warp
(:func:`resample_onto_scan`), so the two cannot differ.
"""
import time
from dataclasses import dataclass, field, fields

import numpy as np

from stages.registration.cleanup import CleanupParams, cleanup
from stages.errors import ScanError
from stages.registration.landmarks import LandmarkParams, find_landmarks
from stages.registration.resample import ResampleParams, resample
from stages.registration.warp import WarpParams, warp
from stages.registration.workcopy import onto_scan

@dataclass(frozen=True)
class RegistrationParams:
    """The parameters of the four registration stages.

    Attributes
    ----------
    cleanup : CleanupParams
    landmarks : LandmarkParams
    warp : WarpParams
    resample : ResampleParams
    """

    cleanup: CleanupParams = field(default_factory=CleanupParams)
    landmarks: LandmarkParams = field(default_factory=LandmarkParams)
    warp: WarpParams = field(default_factory=WarpParams)
    resample: ResampleParams = field(default_factory=ResampleParams)

    @classmethod
    def from_dict(cls, d):
        """From a mapping stage -> {parameter: value} (the catalog's ``stages:``).

        Missing stages/parameters take their defaults. Raises ValueError for an
        unknown stage or parameter, or a bad value."""
        d = dict(d or {})
        unknown = set(d) - set(STAGES)
        if unknown:
            raise ValueError(f"unknown stage(s): {', '.join(sorted(unknown))}")
        return cls(**{s: PARAM_CLASSES[s].from_dict(d.get(s) or {}) for s in STAGES})

    def to_dict(self):
        """Mapping stage -> {parameter: value} (plain YAML/JSON types)."""
        return {s: getattr(self, s).to_dict() for s in STAGES}


#: the four stages, in run order: the fields of :class:`RegistrationParams`
STAGES = tuple(f.name for f in fields(RegistrationParams))
#: stage -> its parameter class
PARAM_CLASSES = {f.name: f.default_factory for f in fields(RegistrationParams)}


@dataclass(frozen=True, eq=False)
class Registration:
    """One registered scan (V = reference vertices, L = landmarks).

    Attributes
    ----------
    registered : (V, 3) float
        Registered vertices in the scan's frame (mm); missing vertices filled
        from the inverse warp (see ``valid``).
    valid : (V,) bool
        Vertices found on the scan by the ray cast.
    triangle : (V,) int
        Hit triangle in ``faces`` of the *cleaned* scan (-1 when missing); for a
        scan cleaned as its working copy (``stages.registration.workcopy``), in the working
        copy's faces (``cleaned_faces``).
    barycentric : (V, 3) float
    distance : (V,) float
        Signed ray distance t (mm, warped frame; NaN when missing).
    landmarks : (L, 3) float
        q_i on the scan (mm, scan frame).
    landmark_residual : (L,) float
    landmark_confidence : (L,) float
    rigid, affine : (4, 4) float
        T_r and T_a (reference -> scan, mm).
    local : (L, 4, 4) float
        The local affines T_a,i.
    cleaned_vertices : (n, 3) float
    cleaned_faces : (m, 3) int
    removed : dict
        Cleanup removal counts.
    timings : dict
        Wall-clock seconds per stage (``cleanup``, ``landmarks``, ``warp``, ``resample``).
    cpu_seconds : dict
        CPU seconds of this process per stage (``time.process_time``; the
        one-core cost when BLAS runs single-threaded, robust to a busy machine).
    kind : (V,) int8 or None
        How each vertex was found (:attr:`stages.registration.resample.ResampleResult.kind`:
        0 missing, 1 ray hit, 2 rim, 3 back of a thin sheet).
    scan_triangle, scan_barycentric, on_scan : (V,) int, (V, 3) float, (V,) bool or None
        Only for a scan cleaned as its working copy: ``registered`` is then each
        point moved onto the full-resolution scan (:func:`stages.registration.workcopy.onto_scan`,
        within ``cleanup.scan_tolerance_mm``) and these locate it in the scan's *own*
        faces (-1 / 0 where ``on_scan`` is False: the working copy's point is kept).
    """

    registered: np.ndarray
    valid: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    distance: np.ndarray
    landmarks: np.ndarray
    landmark_residual: np.ndarray
    landmark_confidence: np.ndarray
    rigid: np.ndarray
    affine: np.ndarray
    local: np.ndarray
    cleaned_vertices: np.ndarray
    cleaned_faces: np.ndarray
    removed: dict
    timings: dict
    cpu_seconds: dict = field(default_factory=dict)
    kind: np.ndarray = None
    scan_triangle: np.ndarray = None
    scan_barycentric: np.ndarray = None
    on_scan: np.ndarray = None

    @property
    def coverage(self):
        """Fraction of valid reference vertices."""
        return float(self.valid.mean())

    @property
    def transforms(self):
        """(2 + L, 4, 4) float: rigid, affine, then the L local affines."""
        return np.concatenate([self.rigid[None], self.affine[None], self.local])

    def arrays(self):
        """The arrays of ``registration.npz`` (mm): registered, valid, triangle,
        barycentric, landmarks, landmark_residual, transforms, rigid, affine,
        local, timings (seconds in STAGES order). For a scan cleaned as its working
        copy (``on_scan`` set), as ``mfm export``: triangle / barycentric into the
        scan's own faces, plus on_scan, work_triangle, work_barycentric (the hit on
        ``cleaned_faces``)."""
        out = dict(registered=self.registered, valid=self.valid,
                   triangle=self.triangle.astype(np.int64), barycentric=self.barycentric,
                   landmarks=self.landmarks, landmark_residual=self.landmark_residual,
                   transforms=self.transforms, rigid=self.rigid, affine=self.affine,
                   local=self.local,
                   timings=np.array([self.timings.get(s, np.nan) for s in STAGES]))
        if self.on_scan is not None:
            out.update(triangle=np.asarray(self.scan_triangle, np.int64),
                       barycentric=np.asarray(self.scan_barycentric, np.float64),
                       on_scan=np.asarray(self.on_scan, bool),
                       work_triangle=self.triangle.astype(np.int64),
                       work_barycentric=np.asarray(self.barycentric, np.float64))
        return out


def resample_onto_scan(warped, cleaned_vertices, cleaned_faces, reference, params, fill,
                       scan=None, scan_to_work=None, tolerance_mm=0.5, local=None):
    """The resampling of a warped, cleaned scan (DESIGN.md §2.4), put back onto the full
    scan when it was cleaned as its working copy (:func:`stages.registration.workcopy.onto_scan`).

    Parameters
    ----------
    warped : (n, 3) float
        The cleaned scan's vertices after the warp (mm, reference frame).
    cleaned_vertices : (n, 3) float
        The same vertices before it (mm, scan frame).
    cleaned_faces : (m, 3) int
    reference : stages.template.reference.Reference
    params : ResampleParams
    fill : callable
        ``fill(points (k, 3)) -> (k, 3)``: reference points carried into the scan frame
        (the inverse warp): the places of the missing vertices.
    scan : ((N, 3) float, (M, 3) int) or None
        The full-resolution scan, for a working copy (``scan_to_work`` given).
    scan_to_work : (N,) int or None
        Cleanup's map of a working copy (None: the cleaned scan is the scan).
    tolerance_mm : float
        Cleanup's ``scan_tolerance_mm``.
    local : (L, 4, 4) float or None
        The landmark stage's local affine maps, for the place check
        (:func:`stages.registration.resample.placement`).

    Returns
    -------
    resampled : stages.registration.resample.ResampleResult
    on : stages.registration.workcopy.OnScan or None
        The points moved onto the full scan (working copies only).
    registered : (V, 3) float
        The registered vertices (scan frame, mm): ``on.points`` or ``resampled.registered``.

    Raises
    ------
    ScanError
        ``resample``/``degenerate`` when a registered vertex is not finite.
    """
    rs = resample(warped, cleaned_faces, cleaned_vertices, reference, params, fill=fill,
                  local=local)
    registered, on = rs.registered, None
    if scan_to_work is not None:
        vertices, faces = scan
        on = onto_scan(rs.registered, rs.valid, cleaned_faces, rs.triangle, vertices,
                       np.zeros((0, 3), np.int64) if faces is None else faces, scan_to_work,
                       tolerance_mm=tolerance_mm)
        registered = on.points
    if not np.isfinite(registered).all():
        raise ScanError("resample", "degenerate", "the registration has non-finite vertices")
    return rs, on, registered


def register(vertices, faces, reference, params=RegistrationParams()):
    """Register one scan to the reference topology (DESIGN.md §2.1-2.4).

    Parameters
    ----------
    vertices : (n, 3) float
        Raw scan vertices, mm, scan frame. Not modified.
    faces : (m, 3) int
        Raw scan triangles ((0, 3) for a point cloud).
    reference : stages.template.reference.Reference
    params : RegistrationParams

    Returns
    -------
    Registration

    Raises
    ------
    ScanError
        From the stage that cannot handle the scan (``cleanup``, ``landmarks``,
        ``warp``, ``resample``); the caller adds the scan id (``with_scan``).
    """
    timings, cpu = {}, {}
    clock = [time.perf_counter(), time.process_time()]

    def lap(stage):
        now = [time.perf_counter(), time.process_time()]
        timings[stage], cpu[stage] = now[0] - clock[0], now[1] - clock[1]
        clock[:] = now

    cl = cleanup(vertices, faces, params.cleanup)
    lap("cleanup")
    lm = find_landmarks(cl.vertices, cl.faces, reference, params.landmarks)
    lap("landmarks")
    q = np.asarray(lm.landmarks, dtype=np.float64)
    wr = warp(cl.vertices, q, reference.landmark_points, params.warp,
              confidence=getattr(lm, "confidence", None))
    lap("warp")
    # missing vertices: their ray origin (the reference, or the refined reference)
    # carried back into the scan frame by the inverse warp
    rs, on, registered = resample_onto_scan(
        wr.vertices, cl.vertices, cl.faces, reference, params.resample, wr.to_scan,
        scan=(vertices, faces), scan_to_work=getattr(cl, "scan_to_work", None),
        tolerance_mm=params.cleanup.scan_tolerance_mm, local=getattr(lm, "local", None))
    lap("resample")
    L = len(q)
    local = np.asarray(getattr(lm, "local", np.tile(np.eye(4), (L, 1, 1))), dtype=np.float64)
    return Registration(
        registered=registered, valid=rs.valid, triangle=rs.triangle,
        barycentric=rs.barycentric, distance=rs.distance, landmarks=q,
        landmark_residual=np.asarray(lm.residual, dtype=np.float64),
        landmark_confidence=np.asarray(getattr(lm, "confidence", np.ones(L)), dtype=np.float64),
        rigid=np.asarray(lm.rigid, dtype=np.float64), affine=np.asarray(lm.affine, dtype=np.float64),
        local=local, cleaned_vertices=cl.vertices, cleaned_faces=cl.faces,
        removed=dict(getattr(cl, "removed", {}) or {}), timings=timings, cpu_seconds=cpu,
        kind=rs.kind, scan_triangle=None if on is None else on.triangle,
        scan_barycentric=None if on is None else on.barycentric,
        on_scan=None if on is None else on.on_scan)
