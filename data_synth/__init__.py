"""Synthetic 3D face scans with exact ground truth (DESIGN.md §3).

``make_scan(seed, profile)`` gives one :class:`Scan`; ``write_database(out, n)``
writes a database (PLY scans, truth npz, manifest.csv); ``render_preview``
draws a few scans with their true landmarks.
"""
from .database import (PROFILES, Profile, Scan, make_scan, save_npz, scan_id, scan_seed,
                       write_database)
from .face import neutral_face, pose_matrix
from .preview import render_preview

__all__ = ["PROFILES", "Profile", "Scan", "make_scan", "write_database", "render_preview",
           "neutral_face", "pose_matrix", "scan_seed", "scan_id", "save_npz"]
