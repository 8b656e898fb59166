"""Peer registrations for the benchmarks (not mfm's method; evaluation only).

Both peers get what mfm must find itself: a start from the scan's TRUE landmarks.

- ``nricp_amberg``: trimesh's optimal-step non-rigid ICP (Amberg et al. 2007).
- ``meshmonk``: MeshMonk's pyramid non-rigid registration (White et al. 2019; PyPI
  ``meshmonk``, Apache-2.0), started, as its own demo is, from a similarity fitted to
  5 landmarks: inner eye corners, nose tip, mouth corners (Multi-PIE 39, 42, 30, 48, 54).
"""
import time

import numpy as np

from stages.geometry.procrustes import apply_similarity, similarity_procrustes

#: MeshMonk's 5 start landmarks in the Multi-PIE 68 numbering
FIVE = (39, 42, 30, 48, 54)


def five_point_start(reference, true_landmarks):
    """(V, 3) reference vertices moved by the similarity that takes its 5 start
    landmarks onto the scan's true ones."""
    five = list(FIVE)
    T = similarity_procrustes(reference.landmark_points[five], np.asarray(true_landmarks)[five])
    return apply_similarity(np.asarray(reference.vertices, float), *T)


def run_meshmonk(reference, vertices, faces, true_landmarks):
    """MeshMonk pyramid registration of the reference onto a cleaned scan.

    Parameters
    ----------
    reference : stages.template.reference.Reference
    vertices : (n, 3) float
        Cleaned scan (mm).
    faces : (m, 3) int
    true_landmarks : (68, 3) float
        The scan's true landmarks (only the 5 start points are used).

    Returns
    -------
    registered : (V, 3) float
        The reference vertices on the scan (reference topology).
    seconds : float
        CPU seconds of the registration (the start excluded).
    """
    import meshmonk

    meshmonk.set_log_level("silent")
    src = five_point_start(reference, true_landmarks).astype(np.float32)
    rf = np.asarray(reference.faces, np.int32)
    tv, tf = np.asarray(vertices, np.float32), np.asarray(faces, np.int32)
    t0 = time.process_time()
    res = meshmonk.pyramid_register(
        floating_features=meshmonk.features_from_vertices(src, rf),
        target_features=meshmonk.features_from_vertices(tv, tf),
        floating_faces=rf, target_faces=tf,
        floating_flags=np.ones(len(src), np.float32), target_flags=np.ones(len(tv), np.float32))
    return np.asarray(res.aligned_vertices, np.float64), time.process_time() - t0


def run_nricp(reference, vertices, faces, true_landmarks):
    """trimesh ``nricp_amberg`` of the reference onto a cleaned scan, from the same
    5-point start. Returns (registered (V, 3), CPU seconds)."""
    import trimesh
    from trimesh.registration import nricp_amberg

    src = trimesh.Trimesh(five_point_start(reference, true_landmarks), reference.faces,
                          process=False)
    tgt = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)
    t0 = time.process_time()
    out = nricp_amberg(src, tgt, distance_threshold=10.0)
    return np.asarray(out, np.float64), time.process_time() - t0
