"""Cheap change detection (issue 15 item 2): a scan file's content hash is cached
by its stat key (size, mtime_ns, inode; an object's ETag / version) and read
again only when that key changes; every change of the file is detected."""
import os
import time

import fsspec
import numpy as np

from pipeline import build as B
from pipeline import fingerprint as fp
from pipeline import store as st


def _old(path, seconds_ago=100):
    t = time.time_ns() - int(seconds_ago * 1e9)
    os.utime(path, ns=(t, t))
    return t


class _Counter:
    def __init__(self, monkeypatch):
        self.n = 0
        real = fp.hash_file

        def counting(*a, **k):
            self.n += 1
            return real(*a, **k)
        monkeypatch.setattr(fp, "hash_file", counting)


def test_unchanged_file_not_rehashed(tmp_path, monkeypatch):
    p = tmp_path / "s.ply"
    p.write_bytes(b"x" * 5000)
    _old(p)
    calls = _Counter(monkeypatch)
    h, entry = fp.cached_file_hash(p)
    assert h == fp.hash_bytes(b"x" * 5000) and entry["hash"] == h and calls.n == 1
    for _ in range(3):
        assert fp.cached_file_hash(p, entry) == (h, None)
    assert calls.n == 1


def test_same_size_new_content_detected(tmp_path, monkeypatch):
    p = tmp_path / "s.ply"
    p.write_bytes(b"a" * 5000)
    _old(p, 200)
    h0, entry = fp.cached_file_hash(p)
    p.write_bytes(b"b" * 5000)                 # same size, the write moves the mtime
    _old(p, 100)
    h1, entry1 = fp.cached_file_hash(p, entry)
    assert h1 == fp.hash_bytes(b"b" * 5000) != h0 and entry1["hash"] == h1
    # touched, content unchanged: hashed again, same hash
    _old(p, 50)
    calls = _Counter(monkeypatch)
    assert fp.cached_file_hash(p, entry1)[0] == h1 and calls.n == 1


def test_replaced_file_same_size_and_mtime_detected(tmp_path):
    p, q = tmp_path / "s.ply", tmp_path / "new.ply"
    p.write_bytes(b"a" * 5000)
    t = _old(p)
    h0, entry = fp.cached_file_hash(p)
    q.write_bytes(b"c" * 5000)
    os.utime(q, ns=(t, t))                      # same size, same mtime, other inode
    keep = tmp_path / "keep.ply"
    os.link(p, keep)                            # the old inode stays alive (not reused)
    os.replace(q, p)
    assert os.stat(p).st_mtime_ns == t and os.stat(p).st_size == 5000
    h1, entry1 = fp.cached_file_hash(p, entry)
    assert h1 == fp.hash_bytes(b"c" * 5000) != h0 and entry1 is not None


def test_fresh_file_hashed_but_not_cached(tmp_path):
    p = tmp_path / "s.ply"
    p.write_bytes(b"a" * 10)                    # mtime now: a same-tick write could hide
    h, entry = fp.cached_file_hash(p)
    assert h == fp.hash_bytes(b"a" * 10) and entry is None


def test_object_store_key_is_the_version(monkeypatch):
    fs = fsspec.filesystem("memory")
    fs.pipe("/h2fp/s.ply", b"abc")
    url = "memory:///h2fp/s.ply"
    h, entry = fp.cached_file_hash(url)
    assert h == fp.hash_bytes(b"abc") and entry["stat"].startswith("object:3:")
    calls = _Counter(monkeypatch)
    assert fp.cached_file_hash(url, entry) == (h, None) and calls.n == 0
    fs.rm("/h2fp", recursive=True)
    info = {"size": 3, "ETag": '"e1"', "LastModified": "x"}
    monkeypatch.setattr(type(fs), "info", lambda self, p, **k: dict(info))
    k1 = fp.file_stat_key(url)
    info["ETag"] = '"e2"'
    assert k1 == "object:3:ETag=e1" and fp.file_stat_key(url) == "object:3:ETag=e2"


def test_build_check_reads_the_cache_from_the_store(tmp_path, monkeypatch):
    root = st.open_store(str(tmp_path / "s.zarr"), mode="a")
    p = tmp_path / "a.ply"
    p.write_bytes(np.arange(1000).tobytes())
    _old(p)
    calls = _Counter(monkeypatch)
    h = B._file_hash(root, "a", str(p))
    assert st.scan_attrs(root, "a")["file_cache"]["hash"] == h and calls.n == 1
    root2 = st.open_store(str(tmp_path / "s.zarr"), mode="a")   # a later build
    assert B._file_hash(root2, "a", str(p)) == h and calls.n == 1
    p.write_bytes(np.arange(1000)[::-1].tobytes())
    _old(p, 10)
    assert B._file_hash(root2, "a", str(p)) != h and calls.n == 2
