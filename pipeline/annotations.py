"""Readers of landmark annotations made by people (the user's own convention).

Four formats. A point is one of the 68 Multi-PIE landmarks (``index`` 0–67, the
numbering of the reference's ``landmark_names`` and of ``mfm register``'s
``landmarks.csv``) when it is named by a reference landmark name or an index 0–67;
any other name is one of the user's *own* points (:func:`read_points`; with
``own=True`` every name is, e.g. a lab's points named ``1``..``22``).
NaN for a point that is not annotated:

- ``.csv``: ``index,name,x,y,z`` as ``mfm register`` writes it, or ``name,x,y,z``
  (other columns are ignored; a missing row is a point not annotated; without an
  ``index`` column, or with it empty, the ``name`` column says which point a row is);
- ``.pp``: MeshLab PickedPoints (``<point x= y= z= name= active=/>``; ``name`` is a
  reference landmark name or an index 0–67; inactive points are not annotated);
- ``.ljson``: menpo landmarks (``{"landmarks": {"points": [[x, y, z], ...]}}``, 68
  points in order, or any number named by a names file or by menpo ``labels`` of one
  point each; ``null`` coordinates are not annotated);
- ``.npy``: a (68, 3) float array, or (n, 3) with a names file of n lines; NaN rows
  not annotated.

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


class _Points:
    """The points of one file as they are read: the 68 (NaN rows) and the own ones."""

    def __init__(self, path, names, own=False, strict=False):
        self.path, self.names, self.own, self.strict = path, names, own, strict
        self.p68 = np.full((len(names), 3), np.nan)
        self.mine = {}
        self.lookup = {str(n): i for i, n in enumerate(names)}

    def add(self, name, xyz, where, index=None):
        """Put a point: ``index`` (a Multi-PIE index from an index column), else by name."""
        if index is not None:
            return self._put68(index, xyz, where)
        s = str(name if name is not None else "").strip()
        if not s:
            raise InputError(f"{self.path}: {where}: a point without a name")
        if not self.own and (s in self.lookup or s.lstrip("-").isdigit() or self.strict):
            return self._put68(_index_of(s, self.names, self.path, where), xyz, where)
        if s in self.mine:
            raise InputError(f"{self.path}: {where}: point {s!r} is given twice")
        self.mine[s] = xyz

    def _put68(self, i, xyz, where):
        if np.isfinite(self.p68[i]).any():
            raise InputError(f"{self.path}: {where}: landmark {i} is given twice")
        self.p68[i] = xyz


def _read_csv(path, pts, point_names=None):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip().lower() for h in rows[0]]
    if not {"x", "y", "z"} <= set(header) or not ({"index", "name"} & set(header)):
        raise InputError(f"{path}: expected a header with index,name,x,y,z (as mfm register's "
                         f"landmarks.csv) or name,x,y,z, got {','.join(rows[0])!r}")
    col = {h: header.index(h) for h in ("index", "name", "x", "y", "z") if h in header}
    names = pts.names
    for n, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        where = f"line {n}"
        try:
            xyz = _coords([row[col[c]] for c in "xyz"], path, where)
        except IndexError:
            raise InputError(f"{path}: {where}: expected {len(header)} columns, got {len(row)}")
        given = row[col["name"]].strip() if "name" in col and col["name"] < len(row) else ""
        idx = str(row[col["index"]]).strip() if "index" in col else ""
        if idx and not pts.own:
            if not idx.lstrip("-").isdigit():
                raise InputError(f"{path}: {where}: index {row[col['index']]!r} is not a number")
            i = _index_of(idx, names, path, where)
            if given and given not in (str(names[i]), str(i)):
                raise InputError(f"{path}: {where}: index {i} is {names[i]!s} in the Multi-PIE 68 "
                                 f"numbering, but the row names it {given!r}")
            pts.add(None, xyz, where, index=i)
        elif "index" in col and not idx and not pts.own:
            # mfm register's landmarks.csv: the user's own points have no Multi-PIE index
            if not given:
                raise InputError(f"{path}: {where}: neither an index nor a name")
            if pts.strict:
                continue
            if given in pts.mine:
                raise InputError(f"{path}: {where}: point {given!r} is given twice")
            pts.mine[given] = xyz
        else:
            pts.add(given if given else idx, xyz, where)


def _read_pp(path, pts, point_names=None):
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
        pts.add(p.get("name"), _coords([p.get(c) for c in "xyz"], path, where), where)


def _ordered(path, pts, rows, point_names, labels=None):
    """Rows in file order named by ``point_names`` (a names file), else by ``labels``,
    else the 68 in order."""
    n = len(rows)
    if point_names is not None:
        if len(point_names) != n:
            raise InputError(f"{path}: {n} points but the names file names {len(point_names)}")
        order = list(point_names)
    elif labels is not None and not pts.strict:
        order = labels
    elif n == len(pts.names) and not pts.own:
        order = list(range(n))
    elif pts.strict:
        raise InputError(f"{path}: {n} points, expected {len(pts.names)} (Multi-PIE 68)")
    else:
        raise InputError(f"{path}: {n} points and no names for them: give a names file "
                         f"(one name per line, --names) or the {len(pts.names)} Multi-PIE points")
    for k, (name, xyz) in enumerate(zip(order, rows)):
        if xyz is None:
            continue
        where = f"point {k}"
        if isinstance(name, int):
            pts.add(None, xyz, where, index=name)
        else:
            pts.add(name, xyz, where)


def _read_ljson(path, pts, point_names=None):
    try:
        with open(path) as fh:
            doc = json.load(fh)
        raw = doc["landmarks"]["points"]
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a JSON file ({exc})")
    except (KeyError, TypeError):
        raise InputError(f"{path}: not menpo landmarks (no landmarks.points)")
    rows = []
    for i, p in enumerate(raw):
        if p is None or (isinstance(p, list) and all(v is None for v in p)):
            rows.append(None)
            continue
        if not isinstance(p, list) or len(p) != 3:
            raise InputError(f"{path}: point {i}: expected [x, y, z], got {p!r}")
        rows.append(_coords(p, path, f"point {i}"))
    labels = None
    lab = doc.get("labels") if isinstance(doc, dict) else None
    if isinstance(lab, list) and lab and all(isinstance(g, dict) and len(g.get("mask", [])) == 1
                                            for g in lab):
        by = {int(g["mask"][0]): str(g.get("label", "")) for g in lab}
        if sorted(by) == list(range(len(rows))):
            labels = [by[i] for i in range(len(rows))]
    _ordered(path, pts, rows, point_names, labels)


def _read_npy(path, pts, point_names=None):
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a .npy array ({exc})")
    want = len(pts.names) if point_names is None else len(point_names)
    if a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind not in "fiu" or \
            (pts.strict and a.shape[0] != want):
        raise InputError(f"{path}: array of shape {a.shape} ({a.dtype}), expected "
                         f"({want}, 3) float with NaN rows for missing points")
    a = a.astype(np.float64)
    partial = np.isnan(a).any(axis=1) & ~np.isnan(a).all(axis=1)
    if partial.any() or np.isinf(a).any():
        bad = int(np.flatnonzero(partial | np.isinf(a).any(axis=1))[0])
        raise InputError(f"{path}: row {bad} mixes NaN/inf and numbers {a[bad].tolist()}")
    _ordered(path, pts, [None if np.isnan(r).all() else r for r in a], point_names)


READERS = {".csv": _read_csv, ".pp": _read_pp, ".ljson": _read_ljson, ".npy": _read_npy}


def _scale(path, units):
    try:
        return units_scale(units)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}")


def _read(path, names, units, point_names, own, strict):
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in READERS:
        raise InputError(f"{path}: unknown annotation format {ext or '(no extension)'!r} "
                         f"(use {', '.join(FORMATS)})")
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such annotation file")
    scale = _scale(path, units)
    pts = _Points(path, [str(n) for n in names], own=own, strict=strict)
    READERS[ext](path, pts, None if point_names is None else [str(n) for n in point_names])
    return pts, scale


def read_annotation(path, names, units="mm"):
    """The annotated Multi-PIE landmarks of one scan (a name outside the 68 is an error;
    rows of ``mfm register``'s ``landmarks.csv`` without an index, the user's own
    points, are skipped: :func:`read_points` reads them).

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
    pts, scale = _read(path, names, units, None, own=False, strict=True)
    if not np.isfinite(pts.p68).all(axis=1).any():
        raise InputError(f"{path}: no landmark is annotated")
    return pts.p68 * scale


def read_points(path, names, units="mm", point_names=None, own=False):
    """Every annotated point of one scan: the Multi-PIE 68 and the user's own named points.

    Parameters
    ----------
    path : str
        ``.csv``, ``.pp``, ``.ljson`` or ``.npy``.
    names : (68, ) str
        The reference's landmark names.
    units : str or float
        Units of the coordinates.
    point_names : sequence of str, optional
        Names of the rows of a ``.npy`` / ``.ljson`` file, in order (a names file).
    own : bool
        Every point is an own point, whatever its name (no Multi-PIE lookup).

    Returns
    -------
    p68 : (68, 3) float
        The Multi-PIE landmarks in mm (NaN rows: not annotated).
    own_points : dict
        ``{name: (3,) float}`` in mm, in file order.
    """
    pts, scale = _read(path, names, units, point_names, own=own, strict=False)
    if not np.isfinite(pts.p68).all(axis=1).any() and not pts.mine:
        raise InputError(f"{path}: no landmark is annotated")
    return pts.p68 * scale, {k: v * scale for k, v in pts.mine.items()}


def read_names(path):
    """A names file: one point name per line (blank lines and ``#`` comments skipped)."""
    try:
        with open(path) as fh:
            names = [ln.strip() for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as exc:
        raise InputError(f"{path}: cannot read the names file ({exc.strerror or exc})")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: a name is given twice")
    if not names:
        raise InputError(f"{path}: no names")
    return names


def find_annotation(folder, scan_id):
    """``folder/<scan_id>.<ext>`` for the one format present, or None."""
    hits = [os.path.join(folder, scan_id + ext) for ext in FORMATS
            if os.path.isfile(os.path.join(folder, scan_id + ext))]
    if len(hits) > 1:
        raise InputError(f"{folder}: several annotations of {scan_id}: "
                         f"{', '.join(os.path.basename(h) for h in hits)}")
    return hits[0] if hits else None


def write_annotation_csv(path, points, names, own_points=None):
    """Write (68, 3) mm points as ``index,name,x,y,z`` (NaN rows are left out), then the
    own points ``{name: (3,)}`` with an empty index."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "name", "x", "y", "z"])
        if points is not None:
            for i, (n, p) in enumerate(zip(names, np.asarray(points, float))):
                if np.isfinite(p).all():
                    w.writerow([i, str(n), *(f"{v:.6f}" for v in p)])
        for n, p in (own_points or {}).items():
            if np.isfinite(p).all():
                w.writerow(["", str(n), *(f"{v:.6f}" for v in np.asarray(p, float))])
