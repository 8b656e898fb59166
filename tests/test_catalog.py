"""Catalog loading and validation (pipeline.catalog) and the CLI's exit 2 on bad catalogs."""
import os
import pytest

from pipeline import stagetable
from pipeline.catalog import find_scans, load_catalog
from stages.errors import InputError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def write(path, text):
    path.write_text(text)
    return str(path)


def test_repo_catalog_resolves_paths_against_its_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)          # the cwd must not matter
    cat = load_catalog(os.path.join(REPO, "catalog.yaml"))
    assert cat["database"]["scans"] == os.path.join(REPO, "data/default/scans/*.ply")
    assert cat["store"] == os.path.join(REPO, "store/mfm.zarr")
    assert cat["database"]["synthesize_if_missing"]["out"] == os.path.join(REPO, "data/default")
    assert cat["scheduler"] == {"kind": "distributed", "workers": None}
    assert cat["stages"] == {}                        # overrides only: every default
    assert set(cat.stage_params) == set(stagetable.names())
    assert cat.stage_params["resample"] == stagetable.get("resample").param_class()()
    assert cat.folder == REPO


def test_stage_overrides_of_file_and_command_line(tmp_path):
    """The catalog holds overrides; --<stage>-<parameter> options override the file;
    what is not named keeps its default."""
    p = write(tmp_path / "c.yaml", "database: {scans: s/*.ply}\n"
                                   "stages: {resample: {t_max: 8.0}, warp: {lam: 0.5}}\n")
    cat = load_catalog(str(p), overrides={"stages": {"warp": {"lam": 1.5}}})
    assert cat["stages"] == {"resample": {"t_max": 8.0}, "warp": {"lam": 1.5}}
    assert cat.stage_params["resample"].t_max == 8.0
    assert cat.stage_params["warp"].lam == 1.5
    assert cat.stage_params["resample"].max_angle == 60.0
    with pytest.raises(InputError, match="no_such"):
        load_catalog(str(p), overrides={"stages": {"warp": {"no_such": 1}}})


def test_build_without_a_catalog_file_uses_the_defaults(tmp_path, monkeypatch):
    """`mfm build --scans GLOB` in a folder without catalog.yaml: the defaults, the
    store beside the scans; `mfm init` writes a catalog that validates."""
    from click.testing import CliRunner

    from pipeline.cli import cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "faces").mkdir()
    cat = load_catalog(None, overrides={"scans": "faces/*.obj"})
    assert cat.path is None and cat["stages"] == {}
    assert cat["store"] == str(tmp_path / "faces" / "mfm.zarr")
    assert cat["database"]["scans"] == str(tmp_path / "faces" / "*.obj")
    with pytest.raises(InputError, match="mfm init"):
        load_catalog(None)
    r = CliRunner().invoke(cli, ["init", str(tmp_path / "lab")])
    assert r.exit_code == 0, r.output
    cat = load_catalog(str(tmp_path / "lab" / "catalog.yaml"))
    assert cat["database"]["scans"] == str(tmp_path / "lab" / "scans")
    assert cat["stages"] == {} and cat["model"] == {"components": 5}
    r = CliRunner().invoke(cli, ["init", str(tmp_path / "lab")])
    assert r.exit_code != 0 and "exists" in str(r.exception or r.output)


def test_mfm_build_scans_in_an_empty_folder(tmp_path, monkeypatch):
    """`mfm build --scans GLOB` in a folder without a catalog builds into the store
    beside the scans (stage adapters stubbed: this tests the command, not the method)."""
    import dataclasses

    import numpy as np
    from click.testing import CliRunner

    from helpers import fake_adapters
    from pipeline import store as st
    from pipeline.cli import cli
    from pipeline.io import write_ply

    import pipeline.cmd_build  # noqa: F401  (its options made from the real table first)

    fakes = fake_adapters([])
    monkeypatch.setattr(stagetable, "STAGES", tuple(
        dataclasses.replace(s, run=fakes[s.name]) for s in stagetable.STAGES if s.name in fakes))
    work = tmp_path / "empty"
    (work / "faces").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        write_ply(work / "faces" / f"p{i}.ply", rng.normal(size=(4, 3)),
                  np.array([[0, 1, 2], [1, 2, 3]]))
    monkeypatch.chdir(work)
    r = CliRunner().invoke(cli, ["build", "--scans", "faces/*.ply", "--scheduler",
                                 "synchronous", "--no-report", "-q"])
    assert r.exit_code == 0, r.output
    assert "3 ok, 0 failed" in r.output
    root = st.open_store(str(work / "faces" / "mfm.zarr"), mode="r")
    assert st.list_scans(root) == ["p0", "p1", "p2"]
    assert not (work / "catalog.yaml").exists()


def test_build_options_are_the_stage_table_parameters():
    """Every parameter of every stage of the table is an option of `mfm build` (unset
    unless given) and of `mfm register` (with its default)."""
    import dataclasses

    from pipeline import cmd_build, cmd_register
    from pipeline.options import stage_overrides

    for cmd, given in ((cmd_build.command, False), (cmd_register.command, True)):
        opts = {o.name for o in cmd.params}
        for s in stagetable.STAGES:
            for f in dataclasses.fields(s.param_class()):
                assert f"stage__{s.name}__{f.name}" in opts, (cmd.name, s.name, f.name)
    ctx = cmd_build.command.make_context("build", ["--resample-method", "refined",
                                                   "--cleanup-mesh-point-clouds",
                                                   "--cleanup-size-range-mm", "50", "900"])
    assert stage_overrides(ctx.params) == {"resample": {"method": "refined"},
                                           "cleanup": {"mesh_point_clouds": True,
                                                       "size_range_mm": [50.0, 900.0]}}


def test_parameters_doc_is_up_to_date():
    """docs/parameters.md is what tools/parameters_doc.py writes from the classes."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, os.path.join(REPO, "tools", "parameters_doc.py"),
                        "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_overrides_and_urls(tmp_path, monkeypatch):
    p = write(tmp_path / "c.yaml", "database: {scans: s/*.ply}\nstore: memory://x\n")
    sub = tmp_path / "elsewhere"
    sub.mkdir()
    monkeypatch.chdir(sub)
    cat = load_catalog(p)
    assert cat["store"] == "memory://x"            # URLs are left alone
    assert cat["database"]["scans"] == str(tmp_path / "s/*.ply")
    cat = load_catalog(p, overrides=dict(store="st.zarr", scans="x/*.obj",
                                         scheduler="tcp://127.0.0.1:8786", workers=3))
    assert cat["store"] == str(sub / "st.zarr")    # flags: relative to the cwd
    assert cat["database"]["scans"] == str(sub / "x/*.obj")
    assert cat["scheduler"] == {"kind": "tcp://127.0.0.1:8786", "workers": 3}


@pytest.mark.parametrize("text, words", [
    ("database: {scans: a}\nbogus: 1\n", "unknown section"),
    ("database: {scans: a, units: inch}\n", "units"),
    ("database: {}\n", "database.scans"),
    ("database: {scans: a}\nscheduler: {kind: slurm}\n", "scheduler.kind"),
    ("database: {scans: a}\nscheduler: {workers: 0}\n", "scheduler.workers"),
    ("database: {scans: a}\nstages: {teleport: {}}\n", "unknown stage"),
    ("database: {scans: a}\nstages: {warp: {lam: -1}}\n", "lam"),
    ("database: {scans: a}\nstages: {warp: {no_such_param: 1}}\n", "no_such_param"),
    ("database: {scans: a, synthesize_if_missing: {out: d, n: 0}}\n", "n must be"),
    ("database: [1, 2\n", "not valid YAML"),
    ("- just\n- a list\n", "mapping"),
    ("database: {scans: a}\nreference: my.npz\n", "reference"),
    ("database: {scans: a}\nmodel: {components: 0}\n", "model.components"),
    ("database: {scans: a}\nmodel: {bogus: 1}\n", "unknown key"),
    ("database: {scans: a}\nmodel: {beta: -1}\n", "model.beta must be a number >= 0"),
    ("database: {scans: a}\nquality: {min_coverge: 0.5}\n", "unknown quality threshold"),
    ("database: {scans: a}\nquality: {min_coverage: high}\n", "min_coverage must be a number"),
    ("database: {scans: a}\nquality: {report: 3}\n", "quality.report"),
])
def test_bad_catalogs_raise_input_error(tmp_path, text, words):
    p = write(tmp_path / "bad.yaml", text)
    with pytest.raises(InputError, match=words):
        load_catalog(p)


def test_missing_catalog():
    with pytest.raises(InputError, match="no catalog file"):
        load_catalog("/nonexistent/catalog.yaml")


def test_find_scans_ids_duplicates_and_folders(tmp_path):
    d = tmp_path / "scans"
    (d / "sub").mkdir(parents=True)
    for name in ["a.ply", "b.obj", "bad id.ply", "notes.txt"]:
        (d / name).write_bytes(b"x")
    (d / "sub" / "a.ply").write_bytes(b"y")
    p = write(tmp_path / "c.yaml", "database: {scans: scans}\n")
    got = find_scans(load_catalog(p))                      # a folder: its mesh files
    assert [(s, os.path.basename(f), pr and pr[0]) for s, f, pr in got] == [
        ("a", "a.ply", None), ("b", "b.obj", None), ("bad id", "bad id.ply", "bad_id")]
    p = write(tmp_path / "c2.yaml", "database: {scans: 'scans/**/*.ply'}\n")
    got = find_scans(load_catalog(p))                      # a recursive glob
    dup = [g for g in got if g[2] and g[2][0] == "duplicate_id"]
    assert len(dup) == 1 and dup[0][1] == str(d / "sub" / "a.ply")
    assert "already taken" in dup[0][2][1]


def run_cli(args, capsys):
    """Run ``mfm ARGS`` in this process: (exit status, stderr)."""
    from pipeline.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(args)
    return e.value.code, capsys.readouterr().err


def test_cli_bad_catalog_and_store_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    bad = write(tmp_path / "bad.yaml", "database: {scans: a, units: furlongs}\n")
    for args in (["build", bad], ["status", bad], ["build", str(tmp_path / "none.yaml")]):
        code, err = run_cli(args, capsys)
        assert code == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("mfm: error:"), err
    # an unreadable store: a plain file where the store should be
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "x.ply").write_bytes(b"")
    (tmp_path / "store.zarr").write_text("not a store")
    good = write(tmp_path / "ok.yaml", "database: {scans: s/*.ply}\nstore: store.zarr\n"
                                       "scheduler: {kind: synchronous}\n")
    for args in (["build", good, "--no-report"], ["status", good]):
        code, err = run_cli(args, capsys)
        assert code == 2 and "store" in err and "is a file" in err, err
        assert len(err.strip().splitlines()) == 1
