"""The stage table: a stage added through one row (a toy optional stage) gets its
catalog key, CLI options, store group, fingerprint, status and report columns; when it
fails, the scan stays registered with the stage's own reason."""
import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from helpers import fake_adapters
from pipeline import build as B
from pipeline import stagetable as ST
from pipeline import store as st
from pipeline.catalog import load_catalog
from pipeline.io import write_ply
from pipeline.status import scan_records
from stages.errors import ScanError
from stages.params import StageParams

VERSION = "1"          # the toy stage's version (its module is this one)


@dataclass(frozen=True)
class ToyParams(StageParams):
    """Parameters of the toy stage.

    Attributes
    ----------
    gain : float
        Multiplies the share of valid vertices it reports (a number to change).
    fail_on : str
        Scan id on which the stage raises a ScanError (the toy's bad input).
    """

    gain: float = 1.0
    fail_on: str = "f1"


def run_toy(ctx, scan_id, path, inputs):
    """The toy stage's adapter: the share of valid resampled vertices, times gain."""
    p = ctx.params["toy"]
    if scan_id == p.fail_on:
        raise ScanError("toy", "no_toy", f"scan {scan_id} has no toy data")
    valid = inputs["resample"]["valid"]
    return {"share": np.array([p.gain * valid.mean()])}, {"n_valid": int(valid.sum())}


TOY = ST.Stage("toy", f"{__name__}:ToyParams", __name__, run_toy,
               reads={"resample": ("valid",)}, required=False, summary="a toy stage")


@pytest.fixture
def toy_table(monkeypatch):
    calls = []
    fakes = fake_adapters(calls)
    rows = tuple(dataclasses.replace(s, run=fakes[s.name]) for s in ST.STAGES if s.name in fakes)
    monkeypatch.setattr(ST, "STAGES", rows)
    ST.register_stage(TOY)                  # the one row that adds the stage
    return calls


def _catalog(tmp_path, extra=""):
    scans = tmp_path / "scans"
    scans.mkdir(exist_ok=True)
    rng = np.random.default_rng(2)
    for i in range(3):
        if not (scans / f"f{i}.ply").exists():
            write_ply(scans / f"f{i}.ply", rng.normal(size=(4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))
    cat = tmp_path / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{scans}/*.ply'}}\nstore: '{tmp_path / 's.zarr'}'\n"
                   f"scheduler: {{kind: synchronous}}\n{extra}")
    return load_catalog(str(cat))


def test_a_toy_optional_stage_through_the_table_alone(toy_table, tmp_path):
    assert ST.names()[-1] == "toy" and "toy" not in ST.required_names()
    cat = _catalog(tmp_path)
    assert cat.stage_params["toy"] == ToyParams()                 # a catalog key
    res = B.build(cat, echo=lambda m: None, progress=False, model=False, no_report=True)
    # the toy failed on f1; f1 stays registered, with the toy's own reason
    assert sorted(res.ok) == ["f0", "f1", "f2"] and not res.failed
    assert res.partial == {"f1": {"toy": "no_toy"}}
    assert res.executed["toy"] == 3 and "toy failed on 1" in res.summary()
    root = st.open_store(str(tmp_path / "s.zarr"), mode="r")
    a, attrs = st.read_stage(root, "f0", "toy")                  # a store group
    assert a["share"][0] == pytest.approx(1.0) and attrs["n_valid"] > 0
    assert st.scan_attrs(root, "f1")["stage_failures"]["toy"]["reason"] == "no_toy"
    assert "failure" not in st.scan_attrs(root, "f1")
    rows = {r["scan_id"]: r for r in scan_records(root)}
    assert rows["f1"]["status"] == "ok" and rows["f1"]["toy_reason"] == "no_toy"
    assert rows["f0"]["toy_reason"] is None and rows["f0"]["seconds_toy"] >= 0

    # nothing changed: nothing runs (the toy's cached failure included)
    res = B.build(cat, echo=lambda m: None, progress=False, model=False, no_report=True)
    assert sum(res.executed.values()) == 0 and res.partial == {"f1": {"toy": "no_toy"}}

    # a toy parameter changed: only the toy reruns (its fingerprint holds its params)
    cat = _catalog(tmp_path, "stages: {toy: {gain: 2.0, fail_on: none}}\n")
    res = B.build(cat, echo=lambda m: None, progress=False, model=False, no_report=True)
    assert res.executed == {"toy": 3} and res.partial == {}
    root = st.open_store(str(tmp_path / "s.zarr"), mode="r")
    assert st.read_stage(root, "f1", "toy")[0]["share"][0] == pytest.approx(2.0)
    assert "stage_failures" not in st.scan_attrs(root, "f1")


def test_the_toy_stage_gets_its_options_and_report_column(toy_table):
    from pipeline.options import stage_option_specs
    from pipeline.report._schema import current_schema

    decls = [d for d, stage, *_ in stage_option_specs() if stage == "toy"]
    assert decls == ["--toy-gain", "--toy-fail-on"]
    schema = current_schema()
    assert "toy_reason" in schema and "seconds_toy" in schema


def test_a_bad_table_is_refused():
    late = dataclasses.replace(TOY, name="early", reads={"later": ("x",)})
    with pytest.raises(ValueError, match="does not run before"):
        ST.check_table(ST.STAGES + (late,))
    needs_optional = ST.Stage("after", TOY.params, TOY.module, run_toy, reads={"toy": ("x",)})
    with pytest.raises(ValueError, match="optional"):
        ST.check_table(ST.STAGES + (TOY, needs_optional))
    with pytest.raises(ValueError, match="taken"):
        ST.check_table(ST.STAGES + (ST.STAGES[0],))
