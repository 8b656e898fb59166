"""QC signals and flag rules (stages/qc/quality.py) on constructed inputs."""
import numpy as np
import pytest

from stages.qc.quality import (REASONS, QualityThresholds, double_surface_fraction, flag_reasons,
                            quality_signals, similarity_scale, vertex_normals)


def _rotation(yaw_deg):
    a = np.radians(yaw_deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _scan_of(ref, rng, noise=0.2):
    """A 'scan': the reference face, posed, with range noise and a hole."""
    R, t = _rotation(25.0), np.array([5.0, -30.0, 400.0])
    v = ref.vertices @ R.T + t + rng.normal(0, noise, ref.vertices.shape)
    return v, np.asarray(ref.faces), R, t


def test_clean_registered_scan_is_not_flagged(ref):
    rng = np.random.default_rng(0)
    v, f, R, t = _scan_of(ref, rng)
    valid = np.ones(ref.n_vertices, bool)
    valid[rng.choice(ref.n_vertices, 500, replace=False)] = False
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                        registered=v, valid=valid, distance=np.abs(rng.normal(0, 0.3, len(v))),
                        landmark_residual=np.abs(rng.normal(0, 0.5, 68)),
                        removed={"duplicate_vertices": 3, "small_components": 40,
                                 "null_faces": 7},
                        n_input_vertices=len(v) + 43, scan_vertices=v, scan_faces=f)
    assert s["coverage"] == pytest.approx(1 - 500 / ref.n_vertices)
    assert s["supported"] == pytest.approx(s["coverage"])      # every hit within 2 mm
    assert 0.1 < s["registration_residual"] < 0.35
    assert s["scale"] == pytest.approx(1.0, abs=0.01)
    assert s["cleanup_removed"] == 43
    assert s["double_surface"] < 0.05
    assert 0 <= s["landmark_worst_index"] < 68
    assert flag_reasons(s, QualityThresholds()) == []


def test_far_hits_do_not_count_as_coverage(ref):
    """A registration that slid off the face hits other surfaces far along the normals."""
    rng = np.random.default_rng(3)
    dist = np.abs(rng.normal(0, 0.3, ref.n_vertices))
    dist[: int(0.7 * ref.n_vertices)] = rng.uniform(3, 10, int(0.7 * ref.n_vertices))
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                        registered=ref.vertices, valid=np.ones(ref.n_vertices, bool),
                        distance=dist)
    assert s["coverage"] == 1.0 and s["supported"] == pytest.approx(0.3, abs=0.01)
    assert flag_reasons(s, QualityThresholds()) == ["low_coverage", "registration_residual"]


def test_fit_coverage_without_resampling(ref):
    """Most of the face missing: the reference placed by the global fit finds no scan nearby."""
    rng = np.random.default_rng(4)
    v, f, R, t = _scan_of(ref, rng)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    full = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                           scan_vertices=v, scan_faces=f, global_transform=T)
    assert full["fit_coverage"] > 0.99 and flag_reasons(full, QualityThresholds()) == []
    chin = ref.vertices[ref.landmarks[8]]
    keep = np.linalg.norm(ref.vertices - chin, axis=1) < 40.0          # ~10% of the face
    part = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                           scan_vertices=v[keep], scan_faces=np.zeros((0, 3), int),
                           global_transform=T)
    assert part["fit_coverage"] < 0.3
    assert flag_reasons(part, QualityThresholds()) == ["low_coverage"]


def test_double_surface_scan_is_flagged(ref):
    """Two copies of the face 40 mm apart (misaligned views) vs the single face."""
    rng = np.random.default_rng(1)
    v, f, R, t = _scan_of(ref, rng)
    n = vertex_normals(v, f)
    single = double_surface_fraction(v, n, v, f)
    fractions = []
    for d in ([0, 0, 40.0], [40.0, 0, 0], [0, 40.0, 0], rng.normal(size=3)):
        d = 40.0 * np.asarray(d) / np.linalg.norm(d)
        v2, f2 = np.vstack([v, v + R @ d]), np.vstack([f, f + len(v)])
        fractions.append(double_surface_fraction(v, n, v2, f2))
    # the scan's triangles may be wound the other way round: same answer
    v2, f2 = np.vstack([v, v + R @ [0, 0, 40.0]]), np.vstack([f, f + len(v)])
    assert double_surface_fraction(v, n, v2, f2[:, ::-1]) == pytest.approx(fractions[0])
    th = QualityThresholds()
    assert single < 0.05
    assert min(fractions) > th.max_double_surface, fractions
    valid = np.ones(len(v), bool)
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                        registered=v, valid=valid, scan_vertices=np.vstack([v, v + R @ [0, 0, 40.0]]),
                        scan_faces=np.vstack([f, f + len(v)]))
    assert flag_reasons(s, th) == ["double_surface"]


def test_scale_signal_catches_wrong_units(ref):
    v = ref.vertices / 1000.0  # a scan in metres read as mm, registered onto itself
    assert similarity_scale(v, ref.vertices) == pytest.approx(1e-3)
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                        registered=v, valid=np.ones(len(v), bool))
    assert "scale" in flag_reasons(s, QualityThresholds())


def test_flag_rules_on_constructed_signals():
    th = QualityThresholds()
    good = dict(coverage=0.9, supported=0.85, landmark_median=0.8, landmark_worst=3.0,
                registration_residual=0.4, double_surface=0.01, scale=1.05,
                cleanup_removed_fraction=0.02)
    assert flag_reasons(good, th) == []
    cases = {
        "low_coverage": dict(coverage=0.1),
        "landmark_residual": dict(landmark_worst=th.max_landmark_worst + 1),
        "registration_residual": dict(registration_residual=th.max_registration_residual * 3),
        "double_surface": dict(double_surface=0.6),
        "scale": dict(scale=0.001),
        "cleanup_removed": dict(cleanup_removed_fraction=0.9),
    }
    assert set(cases) == set(REASONS)
    for reason, change in cases.items():
        assert flag_reasons({**good, **change}, th) == [reason]
    assert flag_reasons({**good, "landmark_median": th.max_landmark_median * 2},
                        th) == ["landmark_residual"]
    # valid hits far from the scan do not count as coverage
    assert flag_reasons({**good, "supported": 0.2}, th) == ["low_coverage"]
    assert flag_reasons({**good, "supported": float("nan")}, th) == []
    # a missing signal (nan) breaks no rule; several broken rules give several reasons
    assert flag_reasons({k: float("nan") for k in good}, th) == []
    both = flag_reasons({**good, "coverage": 0.05, "scale": 5.0}, th)
    assert both == ["low_coverage", "scale"]


def test_thresholds_from_catalog_mapping():
    th = QualityThresholds.from_dict({"min_coverage": "0.7", "ray_samples": 200})
    assert th.min_coverage == 0.7 and th.ray_samples == 200 and isinstance(th.ray_samples, int)
    assert QualityThresholds.from_dict(None) == QualityThresholds()
    assert QualityThresholds.from_dict(QualityThresholds().to_dict()) == QualityThresholds()
    with pytest.raises(ValueError, match="unknown QualityThresholds parameter"):
        QualityThresholds.from_dict({"min_coverge": 0.5})
    with pytest.raises(ValueError, match="must be a number"):
        QualityThresholds.from_dict({"min_coverage": "high"})
    with pytest.raises(ValueError, match="must be a number"):
        QualityThresholds(max_scale=None)


def test_inputs_not_mutated(ref):
    v = ref.vertices.copy()
    v.setflags(write=False)
    valid = np.ones(len(v), bool)
    valid.setflags(write=False)
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces, registered=v,
                        valid=valid, scan_vertices=v, scan_faces=ref.faces)
    assert s["coverage"] == 1.0 and np.isnan(s["landmark_median"])


def test_double_surface_without_registration(ref):
    """A scan whose registration failed still gets its double-surface signal (cleaned scan only)."""
    rng = np.random.default_rng(2)
    v, f, R, _ = _scan_of(ref, rng)
    v2, f2 = np.vstack([v, v + R @ [10.0, 0, 39.0]]), np.vstack([f, f + len(v)])
    s = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                        scan_vertices=v2, scan_faces=f2, removed={"spikes": 0},
                        n_input_vertices=len(v2))
    assert np.isnan(s["coverage"]) and np.isnan(s["registration_residual"])
    assert s["cleanup_removed"] == 0 and s["cleanup_removed_fraction"] == 0.0
    assert flag_reasons(s, QualityThresholds()) == ["double_surface"]
    single = quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                             scan_vertices=v, scan_faces=f)
    assert flag_reasons(single, QualityThresholds()) == []
