"""Derive the data files shipped in ``pipeline/data/`` from ICT-FaceKit.

Run once from the repository root (needs ``../shared/data/ict-facekit``)::

    python tools/derive_data.py [ICT_DIR]

Writes (all in millimetres, float32 where large, compressed):

- ``pipeline/data/reference.npz``: the reference template: ICT neutral vertices
  [0, 6706) in ICT order, the triangles among them, area-weighted vertex
  normals, the 68 Multi-PIE landmark vertex indices and their names.
- ``pipeline/data/ict_blendshapes.npz``: the 53 ARKit-style expression
  blendshapes restricted to the reference vertices (for ``mfm animate``).
- ``data_synth/data/ict_synth_identity.npz`` / ``ict_synth_expression.npz``: neutral,
  100 identity modes and 53 expression modes for ICT vertices [0, 11248)
  (face, head, neck) and their triangles, and ``ict_synth_landmarks.npz`` (the 68
  landmark ids), for ``data_synth``.

The content is ICT's (MIT licence, see ``pipeline/data/LICENSE-ICT``); this
script only selects, converts units and changes the file format.
"""
import json
import sys
from pathlib import Path

import numpy as np

N_REF = 6706      # "Narrow face area" of the ICT topology
N_SYNTH = 11248   # face + head and neck
CM_TO_MM = 10.0

LANDMARK_NAMES = (
    [f"jaw_{i:02d}" for i in range(17)]
    + [f"brow_right_{i}" for i in range(5)]
    + [f"brow_left_{i}" for i in range(5)]
    + [f"nose_bridge_{i}" for i in range(4)]
    + [f"nose_base_{i}" for i in range(5)]
    + [f"eye_right_{i}" for i in range(6)]
    + [f"eye_left_{i}" for i in range(6)]
    + [f"lip_outer_{i:02d}" for i in range(12)]
    + [f"lip_inner_{i}" for i in range(8)]
)


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals, (n, 3) float."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.linalg.norm(vn, axis=1, keepdims=True)


def main(ict_dir):
    ict = Path(ict_dir)
    out = Path(__file__).resolve().parents[1] / "pipeline" / "data"
    out.mkdir(parents=True, exist_ok=True)
    synth = Path(__file__).resolve().parents[1] / "data_synth" / "data"
    synth.mkdir(parents=True, exist_ok=True)
    d = np.load(ict / "ict_face_model_light.npz")
    tri = d["triangles"].astype(np.int64)
    lm = d["landmarks_multipie68"].astype(np.int64)
    assert (lm < N_REF).all() and len(LANDMARK_NAMES) == 68
    assert json.loads((ict / "regions_and_landmarks.json").read_text())["face_area"][
        "Narrow face area"]["vertices"] == [0, N_REF]

    neutral = d["neutral_vertices"] * CM_TO_MM
    ref_v = neutral[:N_REF]
    ref_f = tri[(tri < N_REF).all(1)].astype(np.int32)
    np.savez_compressed(
        out / "reference.npz",
        vertices=ref_v.astype(np.float64),
        faces=ref_f,
        normals=vertex_normals(ref_v, ref_f),
        landmarks=lm,
        landmark_names=np.array(LANDMARK_NAMES),
        units=np.array("mm"),
    )
    names = d["expression_names"]
    expr = (d["expression_modes"] * CM_TO_MM).astype(np.float32)
    np.savez_compressed(out / "ict_blendshapes.npz", names=names,
                        modes=expr[:, :N_REF])
    syn_f = tri[(tri < N_SYNTH).all(1)].astype(np.int32)
    np.savez_compressed(
        synth / "ict_synth_identity.npz",
        neutral=neutral[:N_SYNTH].astype(np.float32),
        faces=syn_f,
        identity_modes=(d["identity_modes"][:, :N_SYNTH] * CM_TO_MM).astype(np.float32),
    )
    np.savez_compressed(synth / "ict_synth_expression.npz", names=names,
                        expression_modes=expr[:, :N_SYNTH])
    np.savez_compressed(synth / "ict_synth_landmarks.npz", landmarks=lm,
                        names=np.array(LANDMARK_NAMES))
    for f in sorted(out.glob("*.npz")) + sorted(synth.glob("*.npz")):
        print(f"{f.name}: {f.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/ict-facekit")
