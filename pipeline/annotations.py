"""Readers of landmark annotations made by people (the user's own convention).

Four formats, all giving the 68 Multi-PIE landmarks (``index`` 0–67, the numbering
of the reference's ``landmark_names`` and of ``mfm register``'s ``landmarks.csv``),
NaN for a point that is not annotated:

- ``.csv``: ``index,name,x,y,z`` as ``mfm register`` writes it (other columns are
  ignored; a missing row is a point not annotated; without an ``index`` column the
  ``name`` column says which landmark a row is);
- ``.pp``: MeshLab PickedPoints (``<point x= y= z= name= active=/>``; ``name`` is a
  reference landmark name or an index 0–67; inactive points are not annotated);
- ``.ljson``: menpo landmarks (``{"landmarks": {"points": [[x, y, z], ...]}}``, 68
  points in order; ``null`` coordinates are not annotated);
- ``.npy``: a (68, 3) float array, NaN rows not annotated.

Coordinates are in the scan's units and are returned in mm. Every problem (unknown
format, wrong count, unknown names, NaN or infinite coordinates, no point at all)
raises :class:`stages.errors.InputError` naming the file.
"""
import csv
import json
import os
import xml.etree.ElementTree as ET

import numpy as np

from stages.errors import InputError

from .io import units_scale

N_LANDMARKS = 68
FORMATS = (".csv", ".pp", ".ljson", ".npy")


def _index_of(name, names, path, where):
    """Landmark index of ``name``: a reference landmark name or an integer 0–67."""
    s = str(name).strip()
    lookup = {str(n): i for i, n in enumerate(names)}
    if s in lookup:
        return lookup[s]
    if s.lstrip("-").isdigit():
        i = int(s)
        if 0 <= i < len(names):
            return i
        raise InputError(f"{path}: {where}: landmark index {i} outside 0-{len(names) - 1}")
    raise InputError(f"{path}: {where}: unknown landmark name {s!r} (use the reference's "
                     f"names such as {names[0]!s}, {names[30]!s}, or indices 0-{len(names) - 1})")


def _coords(values, path, where):
    try:
        xyz = np.array([float(v) for v in values], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {where}: coordinates {list(values)!r} are not numbers")
    if not np.isfinite(xyz).all():
        raise InputError(f"{path}: {where}: NaN or infinite coordinates {xyz.tolist()}")
    return xyz


def _put(points, i, xyz, path, where):
    if np.isfinite(points[i]).any():
        raise InputError(f"{path}: {where}: landmark {i} is given twice")
    points[i] = xyz


def _read_csv(path, names):
    points = np.full((len(names), 3), np.nan)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip().lower() for h in rows[0]]
    if not {"x", "y", "z"} <= set(header) or not ({"index", "name"} & set(header)):
        raise InputError(f"{path}: expected a header with index,name,x,y,z (as mfm register's "
                         f"landmarks.csv), got {','.join(rows[0])!r}")
    col = {h: header.index(h) for h in ("index", "name", "x", "y", "z") if h in header}
    for n, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        where = f"line {n}"
        try:
            xyz = _coords([row[col[c]] for c in "xyz"], path, where)
        except IndexError:
            raise InputError(f"{path}: {where}: expected {len(header)} columns, got {len(row)}")
        if "index" in col:
            if not str(row[col["index"]]).strip().lstrip("-").isdigit():
                raise InputError(f"{path}: {where}: index {row[col['index']]!r} is not a number")
            i = _index_of(row[col["index"]], names, path, where)
            given = row[col["name"]].strip() if "name" in col else ""
            if given and given not in (str(names[i]), str(i)):
                raise InputError(f"{path}: {where}: index {i} is {names[i]!s} in the Multi-PIE 68 "
                                 f"numbering, but the row names it {given!r}")
        else:
            i = _index_of(row[col["name"]], names, path, where)
        _put(points, i, xyz, path, where)
    return points


def _read_pp(path, names):
    points = np.full((len(names), 3), np.nan)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"{path}: not a MeshLab PickedPoints file ({exc})")
    found = root.findall(".//point")
    if root.tag != "PickedPoints" and not found:
        raise InputError(f"{path}: not a MeshLab PickedPoints file (root <{root.tag}>)")
    for k, p in enumerate(found):
        where = f"point {k + 1}"
        if p.get("active", "1").strip() in ("0", "false"):
            continue
        if p.get("name") is None:
            raise InputError(f"{path}: {where}: no name (which landmark it is)")
        i = _index_of(p.get("name"), names, path, where)
        _put(points, i, _coords([p.get(c) for c in "xyz"], path, where), path, where)
    return points


def _read_ljson(path, names):
    try:
        with open(path) as fh:
            doc = json.load(fh)
        pts = doc["landmarks"]["points"]
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a JSON file ({exc})")
    except (KeyError, TypeError):
        raise InputError(f"{path}: not menpo landmarks (no landmarks.points)")
    if len(pts) != len(names):
        raise InputError(f"{path}: {len(pts)} points, expected {len(names)} (Multi-PIE 68)")
    points = np.full((len(names), 3), np.nan)
    for i, p in enumerate(pts):
        if p is None or (isinstance(p, list) and all(v is None for v in p)):
            continue
        if not isinstance(p, list) or len(p) != 3:
            raise InputError(f"{path}: point {i}: expected [x, y, z], got {p!r}")
        points[i] = _coords(p, path, f"point {i}")
    return points


def _read_npy(path, names):
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a .npy array ({exc})")
    if a.shape != (len(names), 3) or a.dtype.kind not in "fiu":
        raise InputError(f"{path}: array of shape {a.shape} ({a.dtype}), expected "
                         f"({len(names)}, 3) float with NaN rows for missing points")
    a = a.astype(np.float64)
    partial = np.isnan(a).any(axis=1) & ~np.isnan(a).all(axis=1)
    if partial.any() or np.isinf(a).any():
        bad = int(np.flatnonzero(partial | np.isinf(a).any(axis=1))[0])
        raise InputError(f"{path}: row {bad} mixes NaN/inf and numbers {a[bad].tolist()}")
    return a


READERS = {".csv": _read_csv, ".pp": _read_pp, ".ljson": _read_ljson, ".npy": _read_npy}


def read_annotation(path, names, units="mm"):
    """The annotated landmarks of one scan.

    Parameters
    ----------
    path : str
        ``.csv``, ``.pp``, ``.ljson`` or ``.npy`` (see the module docstring).
    names : (68, ) str
        The reference's landmark names (their order is the Multi-PIE 68 numbering).
    units : str or float
        Units of the coordinates (the scan's): ``mm``, ``cm``, ``m`` or mm per unit.

    Returns
    -------
    points : (68, 3) float
        Landmark positions in mm; NaN rows are points not annotated.
    """
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in READERS:
        raise InputError(f"{path}: unknown annotation format {ext or '(no extension)'!r} "
                         f"(use {', '.join(FORMATS)})")
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such annotation file")
    try:
        scale = units_scale(units)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}")
    points = READERS[ext](path, [str(n) for n in names])
    if not np.isfinite(points).all(axis=1).any():
        raise InputError(f"{path}: no landmark is annotated")
    return points * scale


def find_annotation(folder, scan_id):
    """``folder/<scan_id>.<ext>`` for the one format present, or None."""
    hits = [os.path.join(folder, scan_id + ext) for ext in FORMATS
            if os.path.isfile(os.path.join(folder, scan_id + ext))]
    if len(hits) > 1:
        raise InputError(f"{folder}: several annotations of {scan_id}: "
                         f"{', '.join(os.path.basename(h) for h in hits)}")
    return hits[0] if hits else None


def write_annotation_csv(path, points, names):
    """Write (68, 3) mm points as ``index,name,x,y,z`` (NaN rows are left out)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "name", "x", "y", "z"])
        for i, (n, p) in enumerate(zip(names, np.asarray(points, float))):
            if np.isfinite(p).all():
                w.writerow([i, str(n), *(f"{v:.6f}" for v in p)])
