"""Colour in the build (issue 27 items 2-3): the optional colour stage of the stage table
on a database mixing per-vertex-coloured, textured, texture-less and uncoloured scans;
its reasons; a changed texture reruns only colour; the colour model from the coloured
scans beside a shape model bit-identical to the build without the colour stage."""
import os
import shutil

import numpy as np
import pytest
import zarr

import data_synth as ds
from pipeline import stagetable as ST
from pipeline.build import build
from pipeline.catalog import load_catalog
from pipeline.modelbuild._colour import load_colour_model, stored_srgb
from stages.model import colour as MC
from stages.model import pca


def _catalog(folder, store):
    cat = folder / f"{os.path.basename(store)}.yaml"
    cat.write_text(f"database: {{scans: '{folder}/scans'}}\nstore: '{store}'\n"
                   "scheduler: {kind: synchronous}\n")
    return load_catalog(str(cat))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("colourbuild")
    scans = folder / "scans"
    scans.mkdir()
    truth = {}
    for name, seed, n, colour in (("v", 40, 3, "vertex"), ("t", 41, 2, "texture"),
                                  ("n", 42, 1, None)):
        m = ds.write_database(folder / name, n, seed=seed, progress=False, colour=colour)
        for f in os.listdir(folder / name / "scans"):
            shutil.copy(folder / name / "scans" / f, scans / f)
        for sid, t in zip(m.scan_id, m.truth):
            truth[sid] = ds.load_truth(folder / name / t)
    os.remove(scans / "realistic-41-0001.png")            # a texture gone missing
    res = build(_catalog(folder, folder / "c.zarr"), echo=lambda m: None, progress=False,
                no_report=True)
    return folder, res, truth


def test_colour_stage_in_the_build(built):
    folder, res, truth = built
    assert not res.failed and len(res.ok) == 6                    # every shape registers
    assert res.partial == {"realistic-41-0001": {"colour": "texture_missing"}}
    root = zarr.open_group(str(folder / "c.zarr"), mode="r")
    # a file without colour: an empty colour stage, no failure
    plain = root["scans/realistic-42-0000/colour"]
    assert plain.attrs["source"] == "none" and not np.asarray(plain["valid"][...]).any()
    a = root["scans/realistic-41-0001"].attrs.asdict()
    assert "texture 'realistic-41-0001.png' not found" in a["stage_failures"]["colour"]["message"]
    for sid in ("realistic-40-0000", "realistic-40-0002", "realistic-41-0000"):
        g = root[f"scans/{sid}/colour"]
        col, valid = stored_srgb(g["colour"][...]), np.asarray(g["valid"][...])
        rvalid = np.asarray(root[f"scans/{sid}/resample/valid"][...])
        assert valid.sum() >= 0.98 * rvalid.sum() and not (valid & ~rvalid).any()
        de = MC.delta_e(col[valid], truth[sid]["reference_colour"][valid])
        assert np.median(de) < 1.5 and np.percentile(de, 95) < 5, sid


def test_colour_model_beside_a_bit_identical_shape_model(built):
    folder, res, truth = built
    root = zarr.open_group(str(folder / "c.zarr"), mode="r")
    info = root["colour_model"].attrs.asdict()
    assert info["committed"] and info["n_used"] == 4 and info["space"] == "lab"
    assert sorted(info["scans_used"]) == ["realistic-40-0000", "realistic-40-0001",
                                          "realistic-40-0002", "realistic-41-0000"]
    model, space = load_colour_model(root)
    # the coloured scans' colours are reconstructed from the model better than by its mean
    sid = "realistic-40-0001"
    g = root[f"scans/{sid}/colour"]
    col, valid = stored_srgb(g["colour"][...]), np.asarray(g["valid"][...])
    x = MC.to_space(col, space)
    rec = MC.from_space(pca.reconstruct(model, pca.project_partial(model, x, valid, 1.0)), space)
    mean = MC.from_space(model.mean_face(), space)
    t = truth[sid]["reference_colour"]
    assert np.median(MC.delta_e(rec, t)) < 0.6 * np.median(MC.delta_e(mean, t))
    # mfm export --what model: coloured mean / modes, the colour model arrays
    from pipeline.modelbuild import export_model
    from pipeline.io import read_colour

    paths = export_model(root, folder / "exp")
    names = {os.path.basename(p) for p in paths}
    assert {"colour_model.npz", "colour_mean.ply", "colour_rest_pc1_plus3sd.ply",
            "mean.ply"} <= names
    mean_c = read_colour(folder / "exp" / "colour_mean.ply").colours
    plus = read_colour(folder / "exp" / "colour_rest_pc1_plus3sd.ply").colours
    assert np.percentile(MC.delta_e(mean_c, plus), 90) > 2    # a mode changes its region
    assert np.allclose(read_colour(folder / "exp" / "mean.ply").colours, mean_c)
    # the same build without the colour stage: the shape model is bit-identical
    row = ST.get("colour")
    ST.unregister_stage("colour")
    try:
        res2 = build(_catalog(folder, folder / "s.zarr"), echo=lambda m: None, progress=False,
                     no_report=True)
    finally:
        ST.register_stage(row)
    assert res2.ok == res.ok
    other = zarr.open_group(str(folder / "s.zarr"), mode="r")
    assert "colour_model" not in other
    arrays = [n for n, a in other["model"].arrays()] + [
        f"regions/{r}/{n}" for r in other["model/regions"].group_keys()
        for n, _ in other[f"model/regions/{r}"].arrays()]
    assert len(arrays) >= 20
    for n in arrays:
        a, b = root["model"][n][...], other["model"][n][...]
        assert a.dtype == b.dtype and np.array_equal(a, b), n


def test_a_changed_texture_reruns_only_colour(built):
    folder, res, truth = built
    root = zarr.open_group(str(folder / "c.zarr"), mode="r")
    before = root["scans/realistic-41-0000/colour"].attrs["mean_srgb"]
    png = folder / "scans" / "realistic-41-0000.png"
    from PIL import Image

    img = np.asarray(Image.open(png)).copy()
    Image.fromarray((img * 0.8).astype(np.uint8)).save(png)
    res3 = build(_catalog(folder, folder / "c.zarr"), echo=lambda m: None, progress=False,
                 no_report=True)
    assert dict(res3.executed) == {"colour": 1}
    root = zarr.open_group(str(folder / "c.zarr"), mode="r")
    after = root["scans/realistic-41-0000/colour"].attrs["mean_srgb"]
    assert after[0] < before[0] - 0.05


def test_sample_draws_coloured_faces(built):
    import subprocess
    import sys
    from pathlib import Path

    from pipeline.io import read_colour, read_mesh

    folder, res, truth = built
    out = folder / "samples"
    mfm = str(Path(sys.executable).with_name("mfm"))
    r = subprocess.run([mfm, "sample", "--model", str(folder / "c.zarr"), "--n", "3",
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cols = [read_colour(out / f"sample_00{i}.ply").colours for i in range(3)]
    assert all(c.shape == (6706, 3) for c in cols)
    assert np.median(MC.delta_e(cols[0], cols[1])) > 0.5          # different faces' colours
    with np.load(out / "params.npz") as p:
        assert p["colour_params"].shape == (3, 5, 5)
    # the shapes are the colourless command's: the same seed, the same faces
    from stages.applications import sample
    from pipeline.modelbuild import load_model

    faces, _ = sample(load_model(str(folder / "c.zarr")), 3, seed=0, sigma=1.0)
    assert np.allclose(read_mesh(out / "sample_001.ply")[0], faces[1], atol=1e-4)


def test_colour_of_a_scan_registered_on_its_working_copy(tmp_path):
    """A scan above the cleanup budget: its registration is put back onto the full scan
    (on_scan), the colour read there; the rest through the working copy."""
    from data_synth import albedo as A
    from data_synth.ply import write_ply

    s = ds.make_scan(5, "realistic", colour="vertex")
    (tmp_path / "scans").mkdir()
    write_ply(tmp_path / "scans" / "s1.ply", s.vertices, s.faces,
              colours=A.encode(s.colour["linear"]))
    cat = tmp_path / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{tmp_path}/scans/*.ply'}}\nstore: '{tmp_path}/s.zarr'\n"
                   "scheduler: {kind: synchronous}\nstages: {cleanup: {max_vertices: 20000, "
                   "working_vertices: 15000}, resample: {method: paper}}\n")
    res = build(load_catalog(str(cat)), echo=lambda m: None, progress=False, model=False,
                no_report=True)
    assert res.ok == ["s1"] and not res.partial
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    assert np.asarray(root["scans/s1/resample/on_scan"][...]).sum() > 4000
    g = root["scans/s1/colour"]
    col, valid = stored_srgb(g["colour"][...]), np.asarray(g["valid"][...])
    assert valid.sum() >= 0.98 * np.asarray(root["scans/s1/resample/valid"][...]).sum()
    de = MC.delta_e(col[valid], s.truth["reference_colour"][valid])
    assert np.median(de) < 1.0 and np.percentile(de, 95) < 4.0


def test_fit_writes_the_face_in_its_colours(built, tmp_path):
    """`mfm fit` of a coloured scan with a colour model: the scan's colour at the fitted
    face, the colour model fitted to it; its colour nearer the truth than the mean's."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    folder, res, truth = built
    sid = "realistic-40-0001"
    out = tmp_path / "fit"
    mfm = str(Path(sys.executable).with_name("mfm"))
    r = subprocess.run([mfm, "fit", str(folder / "scans" / f"{sid}.ply"), "--model",
                        str(folder / "c.zarr"), "--out", str(out)], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "reconstruction_colour.ply").is_file()
    with np.load(out / "colour.npz") as c:
        model_col, measured = c["model"], c["measured_valid"]
        assert c["params"].shape == (5, 5) and measured.mean() > 0.5
    root = zarr.open_group(str(folder / "c.zarr"), mode="r")
    model, space = load_colour_model(root)
    t = truth[sid]["reference_colour"]
    mean_err = np.median(MC.delta_e(MC.from_space(model.mean_face(), space), t))
    assert np.median(MC.delta_e(model_col, t)) < 0.5 * mean_err
    assert json.loads((out / "params.json").read_text())["colour"]["space"] == "lab"


def test_repair_colours_the_missing_part_from_the_model(built, tmp_path):
    """`mfm repair` of a partial coloured scan (20-30% of the face): the measured colour
    kept with a transition, the missing part's colour from the colour model, nearer the
    truth there than the mean colour (issue 27: <= 0.8x)."""
    import subprocess
    import sys
    from pathlib import Path

    from pipeline.io import read_colour

    folder, res, truth = built
    m = ds.write_database(tmp_path / "p", 1, seed=78, profile="partial", progress=False,
                          colour="vertex")
    t = ds.load_truth(tmp_path / "p" / m.truth[0])
    out = tmp_path / "rep.ply"
    mfm = str(Path(sys.executable).with_name("mfm"))
    r = subprocess.run([mfm, "repair", str(tmp_path / "p" / m.file[0]), "--model",
                        str(folder / "c.zarr"), "--out", str(out)], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    col = read_colour(tmp_path / "rep_colour.ply").colours
    model, space = load_colour_model(zarr.open_group(str(folder / "c.zarr"), mode="r"))
    mean = MC.from_space(model.mean_face(), space)
    miss, tc = ~t["measured"], t["reference_colour"]
    assert miss.mean() > 0.6
    assert np.median(MC.delta_e(col[miss], tc[miss])) < \
        0.8 * np.median(MC.delta_e(mean[miss], tc[miss]))
    assert np.median(MC.delta_e(col[~miss], tc[~miss])) < 1.5        # measured colour kept


def test_evaluate_reports_the_colour_model_in_delta_e(built):
    """`mfm evaluate --json` of a store with a colour model: the colour model's C, G, S
    beside the shape figures, G (ΔE) of the held-out coloured face below the mean colour's,
    C non-decreasing; the text output has its table."""
    import json

    from click.testing import CliRunner

    from pipeline.cmd_evaluate import command

    folder, res, truth = built
    r = CliRunner().invoke(command, ["--store", str(folder / "c.zarr"), "--json",
                                     "--max-components", "3", "--samples", "5"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    col = doc["colour"]
    assert "G" in doc["regional"] and col["space"] == "lab" and col["c"] == [1, 2, 3]
    assert col["n_train"] >= 3 and col["n_test"] >= 1
    assert not set(col["split"]["test"]) & set(col["split"]["train"])
    assert np.all(np.diff(col["C"]) >= 0) and 0 < col["C"][0] <= col["C"][-1] <= 1
    assert max(col["G"]) < col["mean_colour_G"]
    assert all(s > 0 for s in col["S"])
    text = CliRunner().invoke(command, ["--store", str(folder / "c.zarr"),
                                        "--max-components", "2", "--samples", "3"])
    assert text.exit_code == 0 and "colour model (lab)" in text.output


def test_catalog_colour_options_change_the_colour_model_only(built, tmp_path):
    """`model: colour: {space, components}` in the catalog: the colour model rebuilt in
    that space with that many components, the shape model bit-identical; bad options
    are one InputError naming the key."""
    from stages.errors import InputError

    folder, res, truth = built
    shutil.copytree(folder / "c.zarr", tmp_path / "o.zarr")
    cat = tmp_path / "o.yaml"
    cat.write_text(f"database: {{scans: '{folder}/scans'}}\nstore: '{tmp_path / 'o.zarr'}'\n"
                   "scheduler: {kind: synchronous}\n"
                   "model: {colour: {space: linear_rgb, components: 3}}\n")
    res2 = build(load_catalog(str(cat)), echo=lambda m: None, progress=False, no_report=True)
    assert res2.ok == res.ok and res2.model["colour"]["n_used"] == 4
    a, b = (zarr.open_group(str(p), mode="r") for p in (folder / "c.zarr", tmp_path / "o.zarr"))
    ia, ib = a["colour_model"].attrs.asdict(), b["colour_model"].attrs.asdict()
    assert (ia["space"], ia["c"], ib["space"], ib["c"]) == ("lab", 5, "linear", 3)
    for r in a["colour_model/regions"].group_keys():
        assert a[f"colour_model/regions/{r}/components"].shape[1] == 5
        assert b[f"colour_model/regions/{r}/components"].shape[1] == 3
    model, space = load_colour_model(b)
    assert space == "linear" and model.n_components == 3
    t = truth["realistic-40-0001"]["reference_colour"]
    assert np.median(MC.delta_e(MC.from_space(model.mean_face(), space), t)) < 15
    arrays = [n for n, _ in a["model"].arrays()] + [
        f"regions/{r}/{n}" for r in a["model/regions"].group_keys()
        for n, _ in a[f"model/regions/{r}"].arrays()]
    assert len(arrays) >= 20
    for n in arrays:
        assert np.array_equal(a["model"][n][...], b["model"][n][...]), n
    assert a["model"].attrs["fingerprint"] == b["model"].attrs["fingerprint"]
    for bad, key in (("{space: hsv}", "model.colour.space"),
                     ("{components: 0}", "model.colour.components"),
                     ("{colours: 3}", "model.colour: unknown key(s) colours"),
                     ("[lab]", "model.colour must be a mapping")):
        cat.write_text(f"database: {{scans: '{folder}/scans'}}\nstore: '{tmp_path}/x.zarr'\n"
                       f"model: {{colour: {bad}}}\n")
        with pytest.raises(InputError, match=key.replace("(", r"\(").replace(")", r"\)")):
            load_catalog(str(cat))
