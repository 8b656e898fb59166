"""The reference template: the fixed topology of every registered face."""
from dataclasses import dataclass, field

import numpy as np

from stages.geometry.mesh import vertex_normals
from stages.geometry.surface import closest_surface_points, surface_points  # noqa: F401
from stages.template.regions import define_regions, edge_graph


@dataclass(frozen=True, eq=False)
class Reference:
    """The annotated reference face (mm): the shipped ICT narrow face area, or a
    user's own template (:func:`prepare_reference`, any vertex count and order).

    Attributes
    ----------
    vertices : (V, 3) float
        Reference vertices in mm (V = 6706 for the shipped template; an own
        template's own count and order).
    faces : (F, 3) int
        Triangles among the vertices.
    normals : (V, 3) float
        Unit vertex normals, pointing out of the face.
    landmarks : (L, ) int
        Vertex indices of the L = 68 Multi-PIE landmarks p_1..p_L (for a landmark
        given as a surface point: the vertex nearest to it, which anchors its
        geodesic patch).
    landmark_names : (L, ) str
    extras : dict
        Optional named arrays shipped with the reference (e.g. region weights).
    landmark_triangles : (L, ) int or None
        Landmarks as points on the reference surface: the triangle of each
        (``mfm calibrate``); None = the landmarks are the vertices ``landmarks``.
    landmark_barycentric : (L, 3) float or None
        Barycentric coordinates of each landmark in its triangle (rows sum to 1).

    Quantities the stages derive from the reference alone (geodesic distances,
    its k-d tree) are computed once per object by :meth:`derived`; the arrays
    above are never changed.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray
    landmark_names: np.ndarray
    extras: dict = field(default_factory=dict)
    landmark_triangles: np.ndarray = None
    landmark_barycentric: np.ndarray = None
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def derived(self, key, compute):
        """``compute(self)``, memoised under the hashable ``key`` (which must name
        every argument of the computation). Not pickled: a copy sent to a worker
        recomputes its own."""
        try:
            return self._derived[key]
        except KeyError:
            value = self._derived[key] = compute(self)
            return value

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_derived"] = {}
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    @property
    def landmark_points(self):
        """(L, 3) float: the landmark positions p_i in mm (vertices, or surface
        points ``Σ_k b_ik v_{f_ik}`` when the landmarks are given as triangle +
        barycentric coordinates)."""
        if self.landmark_triangles is None:
            return self.vertices[self.landmarks]
        return surface_points(self.vertices, self.faces, self.landmark_triangles,
                              self.landmark_barycentric)

    @property
    def n_vertices(self):
        return len(self.vertices)


def with_surface_landmarks(reference, triangles, barycentric):
    """A copy of ``reference`` whose landmarks are the given surface points.

    Parameters
    ----------
    reference : Reference
    triangles : (L, ) int
        Triangle of each landmark on the reference.
    barycentric : (L, 3) float
        Barycentric coordinates in it (rows sum to 1; clipped to >= 0 and renormalised).

    Returns
    -------
    Reference
        Same mesh, names and extras; ``landmarks`` = the vertex nearest to each point.
    """
    tri = np.asarray(triangles, np.int64).copy()
    L = len(reference.landmark_names)
    bary = np.clip(np.asarray(barycentric, np.float64), 0.0, None)
    if tri.shape != (L,) or bary.shape != (L, 3):
        raise ValueError(f"expected ({L},) triangles and ({L}, 3) barycentric coordinates, "
                         f"got {tri.shape} and {bary.shape}")
    if tri.min() < 0 or tri.max() >= len(reference.faces):
        raise ValueError("landmark triangle index out of range")
    bary = bary / bary.sum(axis=1, keepdims=True)
    points = surface_points(reference.vertices, reference.faces, tri, bary)
    corners = np.asarray(reference.faces)[tri]
    d = np.linalg.norm(np.asarray(reference.vertices)[corners] - points[:, None], axis=2)
    nearest = corners[np.arange(L), d.argmin(axis=1)].astype(np.int64)
    for a in (tri, bary, nearest):
        a.setflags(write=False)
    return Reference(vertices=reference.vertices, faces=reference.faces,
                     normals=reference.normals, landmarks=nearest,
                     landmark_names=reference.landmark_names, extras=reference.extras,
                     landmark_triangles=tri, landmark_barycentric=bary)


#: keys of ``Reference.extras`` that hold the user's own named points (``mfm calibrate``)
USER_KEYS = ("user_landmark_names", "user_landmark_triangles", "user_landmark_barycentric")


def with_user_landmarks(reference, names, triangles, barycentric):
    """A copy of ``reference`` that carries the user's own named points (any names,
    not the Multi-PIE 68) as points on its surface, in ``extras`` (so a REF.npz keeps
    them: ``extra_user_landmark_*``).

    Parameters
    ----------
    reference : Reference
    names : (U, ) str
        Unique point names.
    triangles : (U, ) int
        Reference triangle of each point.
    barycentric : (U, 3) float
        Barycentric coordinates in it (clipped to >= 0 and renormalised).

    Returns
    -------
    Reference
        Same mesh and landmarks; ``extras`` with the three :data:`USER_KEYS` (replacing
        any earlier user points).
    """
    names = np.asarray([str(n) for n in names], dtype=str)
    U = len(names)
    tri = np.asarray(triangles, np.int64).reshape(U)
    bary = np.clip(np.asarray(barycentric, np.float64).reshape(U, 3), 0.0, None)
    if len(set(names.tolist())) != U:
        raise ValueError("user point names must be unique")
    if U and (tri.min() < 0 or tri.max() >= len(reference.faces)):
        raise ValueError("user point triangle index out of range")
    if U and not (bary.sum(axis=1) > 0).all():
        raise ValueError("user point barycentric coordinates must not all be 0")
    if U:
        bary = bary / bary.sum(axis=1, keepdims=True)
    extras = {k: v for k, v in (reference.extras or {}).items() if k not in USER_KEYS}
    if U:
        extras.update(user_landmark_names=names, user_landmark_triangles=tri,
                      user_landmark_barycentric=bary)
    return Reference(vertices=reference.vertices, faces=reference.faces,
                     normals=reference.normals, landmarks=reference.landmarks,
                     landmark_names=reference.landmark_names, extras=extras,
                     landmark_triangles=reference.landmark_triangles,
                     landmark_barycentric=reference.landmark_barycentric)


def user_landmarks(reference):
    """The user's own points of ``reference``: (names (U,) str, triangles (U,) int,
    barycentric (U, 3) float); U = 0 when it carries none."""
    ex = reference.extras or {}
    if "user_landmark_names" not in ex:
        return np.zeros(0, str), np.zeros(0, np.int64), np.zeros((0, 3))
    return (np.asarray(ex["user_landmark_names"]).astype(str),
            np.asarray(ex["user_landmark_triangles"], np.int64),
            np.asarray(ex["user_landmark_barycentric"], np.float64))


def user_landmark_points(reference, vertices):
    """The user's own points on a face with the reference topology (a registration's
    map-back: each point's reference triangle + barycentric on the registered vertices).

    Parameters
    ----------
    reference : Reference
    vertices : (V, 3) float
        Registered vertices (reference order), mm; or the reference's own.

    Returns
    -------
    names : (U, ) str
    points : (U, 3) float
        ``Σ_k b_uk x_{f_uk}`` (NaN where a corner is not finite), mm.
    """
    names, tri, bary = user_landmarks(reference)
    if not len(names):
        return names, np.zeros((0, 3))
    return names, surface_points(vertices, reference.faces, tri, bary)


def geodesic_from_points(vertices, faces, sources, limit=np.inf):
    """(n, V) float: shortest-path distance (mm) along the mesh edges from each source
    vertex, ``inf`` beyond ``limit`` (holes of the mesh are not crossed).

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    sources : (n, ) int
        Source vertex ids.
    limit : float
        Largest distance computed (mm).
    """
    from scipy.sparse.csgraph import dijkstra

    G = edge_graph(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    return dijkstra(G, directed=False, indices=np.asarray(sources, np.int64), limit=limit)


#: the landmark a template is oriented by (Multi-PIE 30, the nose tip: in front)
_NOSE_TIP = 30


def prepare_reference(vertices, faces, landmark_points, landmark_names, *, max_offset=5.0,
                      patch_radius=20.0, min_patch_vertices=12, band=12.0):
    """A user's own template as a :class:`Reference` (``mfm reference``).

    The landmarks (68 Multi-PIE positions in mm) are snapped to the closest points of
    the template surface (triangle + barycentric, ``Reference.landmark_triangles``);
    the normals are area-weighted vertex normals, the winding turned when needed so
    that they point out of the face (towards the side of the nose tip); the five
    regions (:func:`stages.template.regions.define_regions`, geodesic, band ``band`` mm) go to
    ``extras`` as for the built-in reference.

    Parameters
    ----------
    vertices : (V, 3) float
        Template vertices in mm (their order is the order of every registered face).
    faces : (F, 3) int
    landmark_points : (68, 3) float
        The template's landmarks in mm (on or near its surface).
    landmark_names : (68, ) str
    max_offset : float
        A landmark farther than this (mm) from the surface is an error (wrong file or units).
    patch_radius : float
        Geodesic radius (mm) of the landmark stage's patches (``LandmarkParams.patch_radius``).
    min_patch_vertices : int
        Least number of template vertices within ``patch_radius`` of each landmark.
    band : float
        Half-width (mm) of the regions' overlap bands.

    Returns
    -------
    reference : Reference
    info : dict
        ``flipped`` (the winding was turned), ``landmark_offset_mm`` (68,) distance of
        each given landmark to the surface, ``patch_vertices`` (68,) template vertices
        in each landmark's geodesic patch, ``edge_length_mm`` (median edge length).

    Raises
    ------
    ValueError
        With a one-line message for a template that cannot serve (no triangles, NaN,
        unused vertices, wrong landmark count, a landmark off the surface, a patch
        with too few vertices).
    """
    X = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    P = np.asarray(landmark_points, np.float64)
    names = np.asarray(landmark_names)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 100:
        raise ValueError(f"the template needs at least 100 vertices (V, 3), got {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError("the template has NaN or infinite vertex coordinates")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError("the template has no triangles (a point cloud cannot be a template)")
    used = np.zeros(len(X), bool)
    used[F.ravel()] = True
    if not used.all():
        raise ValueError(f"{int((~used).sum())} template vertices are in no triangle "
                         "(remove them: every template vertex must lie on its surface)")
    if P.shape != (len(names), 3) or len(names) != 68:
        raise ValueError(f"expected the 68 Multi-PIE landmarks, got {P.shape[0]} points")
    missing = np.flatnonzero(~np.isfinite(P).all(axis=1))
    if len(missing):
        raise ValueError(f"{len(missing)} landmarks are not given (e.g. {names[missing[0]]}, "
                         f"index {missing[0]}): a template needs all 68")
    tri, bary, dist = closest_surface_points(X, F, P)
    far = np.flatnonzero(dist > max_offset)
    if len(far):
        i = far[np.argmax(dist[far])]
        raise ValueError(f"{len(far)} landmarks lie more than {max_offset:g} mm from the template "
                         f"surface (worst {names[i]}: {dist[i]:.1f} mm; wrong file or units?)")
    normals = vertex_normals(X, F)
    nose = surface_points(X, F, tri[[_NOSE_TIP]], bary[[_NOSE_TIP]])[0]
    area = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]).sum(axis=0)
    flipped = bool(np.dot(area, nose - P.mean(axis=0)) < 0)
    if flipped:                       # winding towards the back of the head
        F = F[:, ::-1].copy()
        normals = -normals
    for a in (X, F, normals):
        a.setflags(write=False)
    base = Reference(vertices=X, faces=F, normals=normals,
                     landmarks=np.zeros(68, np.int64), landmark_names=names)
    ref = with_surface_landmarks(base, tri, bary)
    geo = geodesic_from_points(X, F, ref.landmarks, limit=patch_radius)
    counts = np.isfinite(geo).sum(axis=1)
    thin = np.flatnonzero(counts < min_patch_vertices)
    if len(thin):
        i = thin[np.argmin(counts[thin])]
        raise ValueError(f"{len(thin)} landmark patches hold fewer than {min_patch_vertices} "
                         f"template vertices within {patch_radius:g} mm (worst {names[i]}: "
                         f"{counts[i]}): the template is too coarse or not in mm")
    regions = define_regions(ref, band=band, metric="geodesic")
    extras = dict(regions.to_arrays(), region_band_mm=np.float64(band),
                  region_metric=np.array("geodesic"))
    ref = Reference(vertices=ref.vertices, faces=ref.faces, normals=ref.normals,
                    landmarks=ref.landmarks, landmark_names=ref.landmark_names, extras=extras,
                    landmark_triangles=ref.landmark_triangles,
                    landmark_barycentric=ref.landmark_barycentric)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    info = dict(flipped=flipped, landmark_offset_mm=dist, patch_vertices=counts,
                edge_length_mm=float(np.median(np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1))))
    return ref, info
