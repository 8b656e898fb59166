"""Registration composition (cleanup -> landmarks -> warp -> resample), `mfm register`
outputs and its bad-input errors."""
import os

import numpy as np
import pytest

from pipeline.io import write_ply
from stages.registration.register import STAGES, Registration, RegistrationParams, register

SEED = 41  # no other test or benchmark uses it


@pytest.fixture(scope="module")
def scan():
    from data_synth.database import make_scan
    return make_scan(SEED, "realistic")


@pytest.fixture(scope="module")
def registration(scan, ref):
    return register(scan.vertices, scan.faces, ref)


def test_synthesized_scan_registers_within_loose_bounds(scan, registration):
    r = registration
    assert isinstance(r, Registration)
    t = scan.truth
    assert r.registered.shape == (6706, 3) and np.isfinite(r.registered).all()
    lm_err = np.linalg.norm(r.landmarks - t["landmarks"], axis=1)
    assert np.median(lm_err[17:]) < 4.0, lm_err[17:]
    m = r.valid & t["covered"]
    corr = np.linalg.norm(r.registered - t["reference_vertices"], axis=1)[m]
    assert np.median(corr) < 3.0 and np.percentile(corr, 95) < 8.0
    assert m.sum() / t["covered"].sum() > 0.85
    # vertices the scan does not cover are mostly reported missing, not invented
    assert r.valid[~t["covered"]].mean() < 0.5
    # triangle/barycentric reproduce the registered vertices on the cleaned scan
    v, f = r.cleaned_vertices, r.cleaned_faces
    again = np.einsum("ij,ijk->ik", r.barycentric[r.valid], v[f[r.triangle[r.valid]]])
    np.testing.assert_allclose(again, r.registered[r.valid], atol=1e-9)
    assert (r.triangle[~r.valid] == -1).all()
    assert set(r.timings) == set(STAGES) and all(x >= 0 for x in r.timings.values())


def test_params_round_trip_and_errors():
    p = RegistrationParams()
    d = p.to_dict()
    assert set(d) == set(STAGES)
    assert RegistrationParams.from_dict(d) == p
    q = RegistrationParams.from_dict({"warp": {"lam": 2.5}, "resample": {"t_max": 7.0}})
    assert q.warp.lam == 2.5 and q.resample.t_max == 7.0 and q.cleanup == p.cleanup
    with pytest.raises(ValueError, match="unknown stage"):
        RegistrationParams.from_dict({"warpp": {}})
    with pytest.raises(ValueError, match="unknown"):
        RegistrationParams.from_dict({"warp": {"lambda": 1}})
    with pytest.raises(ValueError):
        RegistrationParams.from_dict({"resample": {"t_max": -1}})


def test_registration_params_are_the_stage_tables_required_stages():
    """The pure composition's parameters (RegistrationParams) are the stage table's
    required stages, with the same classes and defaults."""
    from pipeline import stagetable

    assert STAGES == stagetable.required_names()
    defaults = RegistrationParams()
    for s in stagetable.STAGES:
        if s.required:
            assert getattr(defaults, s.name) == s.param_class()(), s.name


def _run(argv, capsys):
    from pipeline.cli import main
    with pytest.raises(SystemExit) as ei:
        main(argv)
    cap = capsys.readouterr()
    return ei.value.code, cap.out, cap.err


def test_cli_writes_the_outputs(tmp_path, scan, ref, capsys):
    import trimesh
    path = tmp_path / "face_cm.ply"
    write_ply(path, scan.vertices / 10.0, scan.faces)           # the scan in cm
    out = tmp_path / "out"
    code, so, se = _run(["register", str(path), "--out", str(out), "--units", "cm",
                         "--warp-lam", "0.5"], capsys)
    assert code == 0, se
    assert "face_cm" in so
    npz = np.load(out / "registration.npz")
    assert set(npz.files) == {"registered", "valid", "triangle", "barycentric", "landmarks",
                              "landmark_residual", "transforms", "rigid", "affine", "local",
                              "timings"}
    shapes = dict(registered=(6706, 3), valid=(6706,), triangle=(6706,), barycentric=(6706, 3),
                  landmarks=(68, 3), landmark_residual=(68,), transforms=(70, 4, 4),
                  rigid=(4, 4), affine=(4, 4), local=(68, 4, 4), timings=(4,))
    for k, s in shapes.items():
        assert npz[k].shape == s, k
    assert npz["valid"].dtype == bool and npz["triangle"].dtype.kind == "i"
    np.testing.assert_array_equal(npz["transforms"][0], npz["rigid"])
    np.testing.assert_array_equal(npz["transforms"][2:], npz["local"])
    # npz in mm (scan frame): close to the truth; the PLY in the scan's units (cm)
    t = scan.truth
    m = npz["valid"] & t["covered"]
    assert np.median(np.linalg.norm(npz["registered"] - t["reference_vertices"], axis=1)[m]) < 3.0
    ply = trimesh.load(out / "registered.ply", process=False)
    assert ply.vertices.shape == (6706, 3)
    np.testing.assert_array_equal(ply.faces, ref.faces)
    np.testing.assert_allclose(ply.vertices * 10.0, npz["registered"], atol=1e-3)
    lines = (out / "landmarks.csv").read_text().splitlines()
    assert lines[0] == "index,name,x,y,z,residual" and len(lines) == 69
    row = lines[31].split(",")
    assert row[0] == "30" and row[1] == str(ref.landmark_names[30])
    np.testing.assert_allclose([float(x) for x in row[2:5]], npz["landmarks"][30] / 10.0, atol=1e-5)


def _bad_inputs(tmp, scan):
    import trimesh
    out = {}
    p = tmp / "empty.ply"
    p.write_bytes(b"")
    out["empty"] = (p, "mm", {("read", "empty")})
    good = tmp / "good.ply"
    write_ply(good, scan.vertices, scan.faces)
    data = good.read_bytes()
    p = tmp / "truncated.ply"
    p.write_bytes(data[: len(data) // 2])
    out["truncated"] = (p, "mm", {("read", "truncated")})
    v = scan.vertices.copy()
    v[10] = [np.nan, 0, np.inf]
    p = tmp / "nan.ply"
    write_ply(p, v, scan.faces)
    out["nan"] = (p, "mm", {("read", "nan")})
    p = tmp / "cloud.ply"
    write_ply(p, scan.vertices, None)
    out["cloud"] = (p, "mm", {("cleanup", "no_faces")})
    sp = trimesh.creation.icosphere(subdivisions=5, radius=90.0)
    p = tmp / "sphere.ply"
    write_ply(p, sp.vertices, sp.faces)
    out["sphere"] = (p, "mm", {("landmarks", "not_a_face"), ("cleanup", "not_a_face")})
    bx = trimesh.creation.box(extents=(150.0, 150.0, 150.0))
    bv, bf = trimesh.remesh.subdivide_to_size(bx.vertices, bx.faces, 5.0)
    p = tmp / "box.ply"
    write_ply(p, bv, bf)
    out["box"] = (p, "mm", {("landmarks", "not_a_face"), ("cleanup", "not_a_face")})
    p = tmp / "metres.ply"
    write_ply(p, scan.vertices / 1000.0, scan.faces)
    out["metres_as_mm"] = (p, "mm", {("cleanup", "units"), ("landmarks", "units")})
    return out


def test_cli_bad_inputs_exit_2_with_one_line(tmp_path, scan, capsys):
    for name, (path, units, expected) in _bad_inputs(tmp_path, scan).items():
        code, so, se = _run(["register", str(path), "--out", str(tmp_path / ("o_" + name)),
                             "--units", units], capsys)
        assert code == 2, (name, se)
        lines = se.strip().splitlines()
        assert len(lines) == 1, (name, se)
        stem = os.path.splitext(os.path.basename(path))[0]
        assert f"scan '{stem}'" in lines[0], (name, lines[0])
        got = {(s, r) for s, r in expected if lines[0].startswith(f"mfm: error: scan '{stem}': {s}:")
               and lines[0].endswith(f"[{r}]")}
        assert got, (name, lines[0])
        assert not (tmp_path / ("o_" + name) / "registration.npz").exists()


def test_cli_bad_option_values(tmp_path, capsys):
    code, so, se = _run(["register", str(tmp_path / "x.ply"), "--out", str(tmp_path / "o"),
                         "--resample-t-max", "-3"], capsys)
    assert code == 2 and "t_max" in se and len(se.strip().splitlines()) == 1
    code, so, se = _run(["register", "--help"], capsys)
    assert code == 0 and "--warp-lam" in so and "--resample-method" in so


def test_every_stage_option_has_help():
    """`mfm register --help`: every --<stage>-<parameter> option of the stage table says
    what it does (a sentence from its params class's Attributes section), not just its
    field name or a unit."""
    import dataclasses

    from pipeline import stagetable
    from pipeline.options import stage_option_specs

    specs = stage_option_specs()
    assert len(specs) == sum(len(dataclasses.fields(s.param_class())) for s in stagetable.STAGES)
    for decl, stage, name, default, what, kw in specs:
        assert what != name and len(what.split()) >= 4, (decl, what)


def test_a_face_laid_upside_down_on_a_forehead_is_never_registered_silently(ref):
    """beyond-extreme-29-0000 (mfm synth --profile beyond-extreme --seed 29): an extreme face
    whose landmarks the landmark stage puts upside down on the forehead, ~93 mm from the
    truth, while the warped scan lies ~1 mm (median) off the reference, under the poor_fit
    limit. The registration either fails with a reason or lands on the face (the synthetic
    truth, evaluation only); with the place check off it is registered silently wrong."""
    import dataclasses

    from data_synth.database import make_scan, scan_seed
    from stages.errors import ScanError

    sc = make_scan(scan_seed(29, 0), "beyond-extreme")

    def error(params):
        r = register(sc.vertices, sc.faces, ref, params)
        return float(np.median(np.linalg.norm(r.landmarks - sc.truth["landmarks"], axis=1)[17:]))

    try:
        assert error(RegistrationParams()) < 5.0
    except ScanError as e:
        assert (e.stage, e.reason) == ("resample", "wrong_place"), e
    off = RegistrationParams(resample=dataclasses.replace(RegistrationParams().resample,
                                                          max_bend=0.0))
    assert error(off) > 30.0   # what the check prevents (if this fails, choose another scan)
