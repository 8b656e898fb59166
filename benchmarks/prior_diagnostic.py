"""What limits the correspondence error (issue 3): a diagnostic, never part of the method.

    OMP_NUM_THREADS=1 python benchmarks/prior_diagnostic.py [--scans 20] [--train 200]
        [--components 40] [--workers 2] [--json FILE]

Every valid vertex of our registration (``stages.registration.register.register``, defaults) is
a ray hit, so it lies on the scan's surface; but a face is smooth: sliding the
correspondence along the surface costs almost no distance, and the correspondence
error (DESIGN.md §4) is such a tangential slide, carried from the landmarks by the
warp. This script asks whether the scan's geometry could pin the
correspondence down given a good enough *prior* on faces.

Each scan (realistic seed 1000: the registration benchmark's scans) is registered as
usual, then a linear shape model x(w) = μ + Σ_k w_k b_k with w ~ N(0, I) and a
similarity pose is fitted to the cleaned scan's surface: robust point-to-plane
Gauss-Newton (Levenberg-Marquardt damped; nearest scan vertex and its normal,
residuals truncated at 1 mm, pairs beyond 5 mm or on the scan border rejected, noise
σ = 0.3 mm) with the Gaussian prior on w, started from our registration's pose. The
fitted model face is compared with the truth vertex by vertex (covered vertices), and
its landmark vertices with the true landmarks (inner 51).
Three priors:

- ``generator``: the synthetic generator's own 100 identity + 53 expression modes
  (an oracle: the method may never use it);
- ``exact``: PCA (``--components``) of ``--train`` other synthetic faces with exact
  correspondences (their truth; realistic seeds 0.., the repair benchmark's
  training faces);
- ``registered``: PCA of the same training faces as our registration gives them
  (what a database of scans provides).

Registrations of the training faces come from the repair benchmark's cache
(``benchmarks/out/cache/<hash of the stage versions>``; computed when missing).
Prints a table and one JSON line.
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != HERE]
sys.path.insert(0, os.path.dirname(HERE))

from data_synth import make_scan  # noqa: E402
from data_synth.database import scan_seed  # noqa: E402
from data_synth.face import load_ict  # noqa: E402
from pipeline.reference import load_reference  # noqa: E402
from stages.geometry.icp import rotation_from_vector  # noqa: E402
from stages.geometry.mesh import boundary_vertices, vertex_normals  # noqa: E402
from stages.geometry.nearest import KDTree  # noqa: E402
from stages.geometry.procrustes import apply_similarity, generalized_procrustes, similarity_procrustes  # noqa: E402
from stages.registration.register import RegistrationParams, register  # noqa: E402

SCAN_SEED = 1000          # the registration benchmark's realistic database
SIGMA = 0.3               # mm, noise of the point-to-plane residuals
CAP = 1.0                 # mm, residual truncation
MAX_DISTANCE = 5.0        # mm, pairs farther apart are rejected


def pca_prior(faces, valid, reference, k):
    """(mean (V, 3), modes (k, V, 3) scaled by their standard deviation, prior (k,) ones:
    w ~ N(0, I)) of faces (N, V, 3) mm after generalised Procrustes on their valid
    vertices."""
    aligned, _ = generalized_procrustes(faces, valid, n_iter=3, reference=reference)
    mean = aligned.mean(0)
    X = (aligned - mean).reshape(len(aligned), -1)
    _, S, Vt = np.linalg.svd(X, full_matrices=False)
    k = min(k, len(S))
    sd = S[:k] / np.sqrt(len(aligned) - 1)
    return mean, (Vt[:k] * sd[:, None]).reshape(k, -1, 3), np.ones(k)


class SurfaceFit:
    """Robust point-to-plane fit of x(w) = s R (μ + Σ w_k b_k) + t to a mesh's surface."""

    def __init__(self, vertices, faces, mean, modes, prior):
        self.v = np.asarray(vertices, dtype=np.float64)
        self.n = vertex_normals(self.v, faces)
        self.border = boundary_vertices(faces, len(self.v))
        self.tree = KDTree(self.v)
        self.mean, self.modes, self.prior = mean, modes, np.asarray(prior, dtype=np.float64)

    def face(self, s, R, t, w):
        return apply_similarity(self.mean + np.tensordot(w, self.modes, 1), s, R, t)

    def energy(self, s, R, t, w):
        X = self.face(s, R, t, w)
        d, i = self.tree.query(X)
        r = np.einsum("ij,ij->i", X - self.v[i], self.n[i])
        ok = (d < MAX_DISTANCE) & ~self.border[i] & (np.abs(r) < CAP)
        e = (np.sum(r[ok] ** 2) + (~ok).sum() * CAP ** 2) / SIGMA ** 2 + np.sum(self.prior * w * w)
        return e, X, i, ok, r

    def fit(self, s, R, t, w, n_iter=30):
        K = len(w)
        lam = 1e-3
        e, X, i, ok, r = self.energy(s, R, t, w)
        for _ in range(n_iter):
            nrm = self.n[i[ok]]
            Xo = X[ok]
            Jw = np.einsum("kij,ij->ik", s * self.modes[:, ok] @ R.T, nrm)
            J = np.hstack([Jw, nrm, np.cross(Xo - t, nrm),
                           np.einsum("ij,ij->i", Xo - t, nrm)[:, None]]) / SIGMA
            H = J.T @ J
            H[:K, :K] += np.diag(self.prior)
            g = J.T @ (r[ok] / SIGMA)
            g[:K] += self.prior * w
            for _ in range(8):
                dx = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
                cand = (s * np.exp(dx[K + 6]), rotation_from_vector(dx[K + 3:K + 6]) @ R,
                        t + dx[K:K + 3], w + dx[:K])
                new = self.energy(*cand)
                if new[0] < e:
                    (s, R, t, w), (e, X, i, ok, r) = cand, new
                    lam = max(lam / 3, 1e-6)
                    break
                lam *= 10
            else:
                break
        return s, R, t, w


def summary(errs):
    x = np.concatenate(errs)
    return {"median": float(np.median(x)), "mean": float(x.mean()),
            "p95": float(np.percentile(x, 95))}


def training_faces(n_train, workers):
    """(truth (N, V, 3), registered (N, V, 3), valid (N, V)) of realistic seeds 0.. from
    the repair benchmark's cache (registered there when missing)."""
    spec = importlib.util.spec_from_file_location("repair_bench", os.path.join(HERE, "repair.py"))
    rb = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = rb          # its worker function must unpickle in the pool
    spec.loader.exec_module(rb)
    cache = os.path.join(HERE, "out", "cache", rb.registration_key())
    os.makedirs(cache, exist_ok=True)
    rows = [r for r in rb.load_scans(range(n_train), cache, workers) if bool(r["ok"])]
    return (np.stack([r["truth"] for r in rows]), np.stack([r["registered"] for r in rows]),
            np.stack([r["valid"] for r in rows]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=20, help="scans fitted (default 20)")
    ap.add_argument("--train", type=int, default=200, help="training faces of the learned priors")
    ap.add_argument("--components", type=int, default=40, help="modes of the learned priors")
    ap.add_argument("--workers", type=int, default=2, help="processes for missing registrations")
    ap.add_argument("--json", default=None, help="also write the JSON summary here")
    a = ap.parse_args(argv)
    ref = load_reference()
    V = ref.n_vertices
    t0 = time.time()
    truth, registered, valid = training_faces(a.train, a.workers)
    ict = load_ict()
    gen_modes = np.concatenate([ict["identity_modes"], ict["expression_modes"]]).reshape(
        -1, len(ict["neutral"]), 3)[:, :V]
    priors = {
        "generator": (ict["neutral"][:V], gen_modes,
                      np.r_[np.ones(len(ict["identity_modes"])),
                            np.full(len(ict["expression_modes"]), 4.0)]),
        "exact": pca_prior(truth, np.ones(truth.shape[:2], bool), ref.vertices, a.components),
        "registered": pca_prior(registered, valid, ref.vertices, a.components),
    }
    errs = {k: [] for k in ("ours", *priors)}
    lm_errs = {k: [] for k in errs}               # inner-51 landmark error (mm)
    per_scan = []
    for i in range(a.scans):
        scan = make_scan(scan_seed(SCAN_SEED, i), "realistic")
        tv = scan.truth["reference_vertices"]
        cov = scan.truth["covered"].astype(bool)
        reg = register(scan.vertices, scan.faces, ref, RegistrationParams())
        row = {"scan": i}
        e = np.linalg.norm(reg.registered - tv, axis=1)[cov & reg.valid]
        errs["ours"].append(e)
        lm_errs["ours"].append(np.linalg.norm(reg.landmarks - scan.truth["landmarks"], axis=1)[17:])
        row["ours"] = float(np.median(e))
        for name, (mean, modes, prior) in priors.items():
            sf = SurfaceFit(reg.cleaned_vertices, reg.cleaned_faces, mean, modes, prior)
            s, R, t = similarity_procrustes(mean, reg.registered, reg.valid.astype(float))
            X = sf.face(*sf.fit(s, R, t, np.zeros(len(modes))))
            e = np.linalg.norm(X - tv, axis=1)[cov]
            errs[name].append(e)
            lm_errs[name].append(np.linalg.norm(X[ref.landmarks] - scan.truth["landmarks"],
                                                axis=1)[17:])
            row[name] = float(np.median(e))
        per_scan.append(row)
        print(f"scan {i:3d}: " + "  ".join(f"{k} {v:.2f}" for k, v in row.items() if k != "scan"),
              flush=True)
    out = {"scans": a.scans, "train": len(truth), "components": a.components,
           "seconds": time.time() - t0, "rows": {k: summary(v) for k, v in errs.items()},
           "inner51_landmarks": {k: summary(v) for k, v in lm_errs.items()},
           "per_scan_median": per_scan}
    label = {"ours": "our registration (paper method + rim rules)",
             "generator": "surface fit, generator's own modes (oracle)",
             "exact": f"surface fit, PCA-{a.components} of {len(truth)} exact faces",
             "registered": f"surface fit, PCA-{a.components} of the same faces, registered"}
    print(f"\ncorrespondence error vs truth on {a.scans} realistic scans (mm)")
    print(f"{'':52s}{'corr median':>12}{'mean':>6}{'p95':>6}{'inner-51 lm median':>20}{'p95':>6}")
    for k, r in out["rows"].items():
        q = out["inner51_landmarks"][k]
        print(f"{label[k]:52s}{r['median']:12.2f}{r['mean']:6.2f}{r['p95']:6.2f}"
              f"{q['median']:20.2f}{q['p95']:6.2f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    print(json.dumps({"corr": out["rows"], "inner51_landmarks": out["inner51_landmarks"]}))


if __name__ == "__main__":
    sys.exit(main())
