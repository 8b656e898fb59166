"""The Zarr store API (pipeline.store) and content fingerprints (pipeline.fingerprint)."""
import numpy as np
import pytest
import zarr

from pipeline import fingerprint as fp
from pipeline import store as st
from stages.errors import InputError, ScanError


@pytest.fixture(params=["local", "memory"])
def root(request, tmp_path):
    url = str(tmp_path / "s.zarr") if request.param == "local" else \
        f"memory://test-{tmp_path.name}"
    return st.open_store(url, mode="w")


def arrays(seed=0):
    rng = np.random.default_rng(seed)
    return {"vertices": rng.normal(size=(2000, 3)), "faces": rng.integers(0, 2000, (3000, 3)),
            "valid": rng.random(50) > 0.5, "empty": np.zeros((0, 3)), "scalar": np.float64(2.5),
            "small": np.r_[rng.normal(size=40), np.nan, -np.inf].reshape(6, 7),
            "codes": rng.integers(-3, 3, (5, 4)).astype(np.int8)}


def test_write_read_roundtrip_is_bitwise(root):
    a = arrays()
    st.write_stage(root, "s1", "cleanup", a, {"version": "1", "removed": {"spikes": 3}}, "fp-1")
    got, attrs = st.read_stage(root, "s1", "cleanup")
    assert set(got) == set(a)
    for k in a:
        assert got[k].dtype == np.asarray(a[k]).dtype and got[k].shape == np.shape(a[k])
        assert np.asarray(a[k]).tobytes() == got[k].tobytes()
    assert attrs["removed"] == {"spikes": 3} and attrs["committed"] is True
    assert st.stage_fingerprint(root, "s1", "cleanup") == "fp-1"
    assert st.stage_fingerprint(root, "s1", "landmarks") is None
    assert st.stage_fingerprint(root, "nope", "cleanup") is None
    # rewriting replaces the arrays and drops stale ones
    st.write_stage(root, "s1", "cleanup", {"vertices": np.ones((2, 3))}, {}, "fp-2")
    got, attrs = st.read_stage(root, "s1", "cleanup")
    assert list(got) == ["vertices"] and attrs["fingerprint"] == "fp-2"
    assert st.list_scans(root) == ["s1"]


def test_small_arrays_live_in_the_stage_attrs(root):
    """Arrays of <= SMALL_ARRAY_ELEMENTS elements are no Zarr arrays of their own (two
    objects and ~15 ms each): the stage's attrs hold them, bit for bit."""
    a = arrays()
    st.write_stage(root, "s1", "landmarks", a, {"version": "1"}, "fp-1")
    grp = root["scans/s1/landmarks"]
    assert set(grp.array_keys()) == {"vertices", "faces"}
    assert set(grp.attrs["small_arrays"]) == {"valid", "empty", "scalar", "small", "codes"}
    got, attrs = st.read_stage(root, "s1", "landmarks", names=["small", "codes"])
    assert got["small"].tobytes() == a["small"].tobytes() and got["codes"].dtype == np.int8
    assert np.isnan(got["small"][5, 5]) and "small_arrays" not in attrs
    got["small"][0, 0] = 1.0                                   # a writable copy
    # a rewrite with a small array where a Zarr array was drops the stale array
    st.write_stage(root, "s1", "landmarks", {"vertices": np.ones((2, 3))}, {}, "fp-2")
    assert list(grp.array_keys()) == [] and st.read_stage(root, "s1", "landmarks")[0][
        "vertices"].tobytes() == np.ones((2, 3)).tobytes()


def test_a_format_1_store_is_read_and_marked_2_when_written(tmp_path):
    path = tmp_path / "old.zarr"
    root = st.open_store(path, mode="w")
    root.attrs["mfm_store"] = 1
    grp = root.require_group("scans/s1/cleanup")        # format 1: every array a Zarr array
    grp.create_array("v", shape=(3, 2), dtype="f8")[...] = np.arange(6.0).reshape(3, 2)
    grp.attrs.put({"committed": True, "fingerprint": "f", "arrays": ["v"]})
    ro = st.open_store(path, mode="r")
    assert ro.attrs["mfm_store"] == 1
    assert st.read_stage(ro, "s1", "cleanup")[0]["v"].tolist() == [[0, 1], [2, 3], [4, 5]]
    assert st.open_store(path).attrs["mfm_store"] == st.STORE_FORMAT == 2
    zarr.open_group(str(path), mode="a").attrs["mfm_store"] = 99
    with pytest.raises(InputError, match="format 99"):
        st.open_store(path, mode="r")


def test_interrupted_write_is_invisible(root, monkeypatch):
    st.write_stage(root, "s1", "warp", arrays(0), {}, "old")
    calls = []
    real = zarr.Group.create_array

    def dying(self, name, **kw):            # die while writing the second array
        calls.append(name)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(self, name, **kw)

    monkeypatch.setattr(zarr.Group, "create_array", dying)
    with pytest.raises(KeyboardInterrupt):
        st.write_stage(root, "s1", "warp", arrays(1), {}, "new")
    monkeypatch.undo()
    assert st.stage_fingerprint(root, "s1", "warp") is None     # neither old nor new
    with pytest.raises(KeyError):
        st.read_stage(root, "s1", "warp")


def test_failures_flags_and_removal(root):
    try:
        raise ScanError("read", "truncated", "PLY body too short")
    except ScanError as exc:
        rec = st.record_failure(root, "bad", "cleanup", exc, fingerprint="f")
    assert rec["stage"] == "read" and rec["task"] == "cleanup" and rec["reason"] == "truncated"
    got = st.scan_failure(root, "bad")
    assert got["exception"] == "ScanError" and "PLY body" in got["message"]
    assert "Traceback" in got["traceback"] and got["fingerprint"] == "f"
    try:
        raise ZeroDivisionError("boom")
    except ZeroDivisionError as exc:
        st.record_failure(root, "bad2", "warp", exc)
    assert st.scan_failure(root, "bad2")["reason"] == "exception"
    st.update_scan_attrs(root, "bad", flags=["x"])
    st.clear_failure(root, "bad")
    assert st.scan_failure(root, "bad") is None and st.scan_attrs(root, "bad")["flags"] == ["x"]
    st.write_stage(root, "good", "cleanup", arrays(), {}, "f")
    st.remove_scan(root, "bad")
    assert st.list_scans(root) == ["bad2", "good"]
    assert st.scan_failure(root, "bad") is None


def test_open_store_errors(tmp_path):
    with pytest.raises(InputError, match="no store"):
        st.open_store(tmp_path / "missing.zarr", mode="r")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        st.open_store(tmp_path / "file")
    g = zarr.open_group(str(tmp_path / "foreign.zarr"), mode="w")
    g.create_array("x", shape=(3,), dtype="f8")
    with pytest.raises(InputError, match="not an mfm store"):
        st.open_store(tmp_path / "foreign.zarr")
    with pytest.raises(InputError, match="bad scan id"):
        st.write_stage(st.open_store(tmp_path / "ok.zarr"), "../evil", "cleanup", {}, {}, "f")
    root = st.open_store(tmp_path / "ok.zarr")
    assert st.open_store(tmp_path / "ok.zarr", mode="r").attrs["mfm_store"] == st.STORE_FORMAT
    assert st.list_scans(root) == []


def test_fingerprints(tmp_path):
    a = arrays()
    assert fp.hash_arrays(a) == fp.hash_arrays(dict(reversed(list(a.items()))))
    b = dict(a, vertices=a["vertices"].copy())
    b["vertices"][3, 1] = np.nextafter(b["vertices"][3, 1], 1)
    assert fp.hash_arrays(a) != fp.hash_arrays(b)                 # one ulp changes it
    assert fp.hash_arrays({"x": np.zeros(4, "f4")}) != fp.hash_arrays({"x": np.zeros(4, "f8")})
    assert fp.hash_arrays({"x": np.zeros((2, 2))}) != fp.hash_arrays({"x": np.zeros(4)})
    p = tmp_path / "f.bin"
    p.write_bytes(b"abc" * 1000000)
    h = fp.hash_file(p)
    assert h == fp.hash_bytes(b"abc" * 1000000)
    k = fp.stage_fingerprint("warp", "1", {"lam": 0.0}, {"landmarks": h})
    assert k == fp.stage_fingerprint("warp", "1", {"lam": 0.0}, {"landmarks": h})
    assert k != fp.stage_fingerprint("warp", "2", {"lam": 0.0}, {"landmarks": h})
    assert k != fp.stage_fingerprint("warp", "1", {"lam": 0.1}, {"landmarks": h})
    assert k != fp.stage_fingerprint("warp", "1", {"lam": 0.0}, {"landmarks": h[::-1]})
