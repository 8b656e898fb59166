"""Synthetic 3D face scans with exact ground truth (DESIGN.md §3).

``make_scan(seed, profile)`` gives one :class:`Scan`; ``write_database(out, n)``
writes a database (PLY scans, truth npz, manifest.csv); ``render_preview``
draws a few scans with their true landmarks; ``load_truth(path)`` reads a truth
file back.

Profiles (:data:`PROFILES`): ``clean`` (frontal, range noise 0.1 mm only),
``realistic`` (~35,000 points, noise 0.2 mm, 2-5 hole blobs, dark-area
drop-outs at brows/eyes/nostrils, 0.5% spikes, 1-3 floating fragments, yaw +-30,
pitch +-15, roll +-10 degrees, translation +-500 mm, mild expressions on ~40% of
scans) and ``hard`` (yaw +-45, pitch/roll +-20, scale +-15%, 10-28% of the face
occluded plus holes, 2% spikes up to 25 mm, 2-5 fragments).

Defect profiles (for fit/repair tests and benchmarks), each a realistic scan
(pose, noise, holes, drop-outs, spikes, fragments as realistic) with: ``partial``
only a disc around a random face point keeping 20-30% of the face (head and neck
outside it gone too); ``half`` one side of the midline missing; ``lower`` mouth,
chin and neck missing; ``upper`` eyes, brows, forehead and scalp missing
(:func:`data_synth.defects.region_cut`); ``corrupt`` 80% of the face measured
wrongly (smooth bumps up to 8 mm along the ray plus 1.5 mm noise), 20% (random
discs) error-free. The truth says which reference vertices are measured correctly
(``measured``) and carries the true surface (``surface_vertices`` and
``surface_faces``). ``turned``: a realistic scan with the face turned up to +-60
degrees yaw and +-25 degrees pitch and roll from the scanner. ``beyond``: a realistic
scan of a face outside the ICT model's span (:mod:`data_synth.population`).

Colour (``make_scan(..., colour=...)``, ``write_database(..., colour=...)``): a
per-identity albedo (:mod:`data_synth.albedo`) recorded as per-vertex PLY colours
or as an OBJ + MTL + PNG texture atlas (:mod:`data_synth.texture`), with optional
per-scan exposure, white balance and baked shading; the true sRGB albedo of the
reference vertices is in the truth (``reference_colour``).

Note: the ICT surface has no eyeballs and the mouth is closed, so every scan has
holes at the eye openings, and the inner-lip and eye-corner landmarks sit at
scan borders.
"""
from .database import (PROFILES, ColourSpec, Profile, Scan, load_truth, make_scan, save_npz,
                       scan_id,
                       scan_seed, write_database)
from .face import neutral_face, pose_matrix
from .preview import render_preview

__all__ = ["PROFILES", "ColourSpec", "Profile", "Scan", "make_scan", "write_database", "render_preview",
           "load_truth", "neutral_face", "pose_matrix", "scan_seed", "scan_id", "save_npz"]
