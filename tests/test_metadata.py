"""Scan metadata (subject, expression): read from a CSV or a file-name pattern, shown in
status and the report, and the identity model built from the neutral scans; bad
metadata gives one line each and the build goes on."""
import dataclasses

import numpy as np
import pytest

from helpers import fake_adapters
from pipeline import build as B
from pipeline import stagetable as ST
from pipeline import store as st
from pipeline.catalog import load_catalog
from pipeline.io import write_ply
from pipeline.metadata import check_spec, read_metadata
from pipeline.status import scan_records
from stages.errors import InputError

IDS = ["s1_neutral", "s1_smile", "s2_neutral", "s2_smile", "s3_neutral", "s4_neutral",
       "s5_smile"]


def test_csv_metadata_rows_and_their_problems(tmp_path):
    csv = tmp_path / "meta.csv"
    csv.write_text("scan_id,subject,expression,session\n"
                   "a,p1,neutral,1\nb,p1,smile,1\nb,p1,smile,2\nzz,p9,neutral,1\nc,p2,smile,3\n")
    spec = check_spec("meta.csv", str(tmp_path), "x")
    md = read_metadata(spec, ["a", "b", "c", "d"])
    assert md.rows == {"a": {"subject": "p1", "expression": "neutral", "session": "1"},
                       "b": {"subject": "p1", "expression": "smile", "session": "1"},
                       "c": {"subject": "p2", "expression": "smile", "session": "3"}}
    assert md.columns == ["subject", "expression", "session"]
    text = "\n".join(md.problems)
    assert len(md.problems) == 3
    assert "'b' is listed twice (line 3 kept)" in text
    assert "'zz' is not in the database" in text
    assert "subject 'p2' has no neutral scan" in text
    # the identity model: neutral scans and scans without metadata
    assert md.identity_scans(["a", "b", "c", "d"]) == ["a", "d"]
    assert md.counts() == {"neutral": 1, "smile": 2}


def test_bad_metadata_specs_are_refused(tmp_path):
    with pytest.raises(InputError, match="named group"):
        check_spec({"pattern": "(.*)_(.*)"}, str(tmp_path), "x")
    with pytest.raises(InputError, match="not a regular expression"):
        check_spec({"pattern": "(?P<subject>"}, str(tmp_path), "x")
    with pytest.raises(InputError, match="one of"):
        check_spec({"csv": "a.csv", "pattern": "(?P<subject>.*)"}, str(tmp_path), "x")
    (tmp_path / "m.csv").write_text("id,subject\nx,1\n")
    with pytest.raises(InputError, match="no scan_id column"):
        read_metadata(check_spec("m.csv", str(tmp_path), "x"), ["x"])


@pytest.fixture
def fake_table(monkeypatch):
    fakes = fake_adapters([])
    rows = tuple(dataclasses.replace(s, run=fakes[s.name]) for s in ST.STAGES if s.name in fakes)
    monkeypatch.setattr(ST, "STAGES", rows)


def test_build_with_expressions_models_identity_from_neutral_scans(tmp_path, fake_table):
    scans = tmp_path / "scans"
    scans.mkdir()
    rng = np.random.default_rng(3)
    for sid in IDS:
        write_ply(scans / f"{sid}.ply", rng.normal(size=(4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))
    cat = tmp_path / "catalog.yaml"
    cat.write_text(
        f"database:\n  scans: '{scans}/*.ply'\n"
        "  metadata: {pattern: '(?P<subject>s[0-9]+)_(?P<expression>[a-z]+)'}\n"
        f"store: '{tmp_path / 's.zarr'}'\nscheduler: {{kind: synchronous}}\n"
        f"quality: {{report: '{tmp_path / 'r.html'}'}}\n"
        "model: {components: 2, rank: 4, qc: false, fill_rounds: 1, procrustes_rounds: 1}\n")
    lines = []
    res = B.build(load_catalog(str(cat)), echo=lines.append, progress=False)
    assert sorted(res.ok) == IDS
    assert [x for x in lines if "metadata" in x] == [
        "mfm build: metadata: subject 's5' has no neutral scan (1 scan(s)): its expressions "
        "are left out of the expression model"]
    root = st.open_store(str(tmp_path / "s.zarr"), mode="r")
    used = root["model"].attrs["scans_used"]
    assert sorted(used) == ["s1_neutral", "s2_neutral", "s3_neutral", "s4_neutral"]
    rows = {r["scan_id"]: r for r in scan_records(root)}
    assert rows["s2_smile"]["subject"] == "s2" and rows["s2_smile"]["expression"] == "smile"
    assert rows["s2_smile"]["status"] == "ok"          # registered, not in the identity model
    html = (tmp_path / "r.html").read_text()
    assert "scans per expression: <b>neutral</b> 4, <b>smile</b> 3" in html
    # a rebuild with the same metadata writes nothing
    res = B.build(load_catalog(str(cat)), echo=lambda m: None, progress=False)
    assert sum(res.executed.values()) == 0 and res.model["skipped"]
