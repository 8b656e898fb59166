"""Pure array functions of the mfm method (Schneider & Eisert; DESIGN.md §2).

A mesh is ``vertices : (n, 3) float`` (mm) and ``faces : (m, 3) int``. Functions
here do no I/O, use no Dask and keep no global state; inputs are never mutated.
``stages`` never imports ``pipeline`` or ``data_synth``.

Floors, each standing only on those before it (``errors`` and ``params`` under all):

1. ``geometry``: mesh normals and graphs, k-d trees, rays, closest points on
   triangles, ICP, Procrustes.
2. ``template``: the reference, its landmarks and regions, their calibration.
3. ``registration``: cleanup, working copy, landmarks, warp, resample, register.
4. ``model``: regional PCA and the model's figures.
5. ``qc``: per-scan quality signals and flags.
6. ``applications``: fit, repair, animate, sample.

The most used classes are importable from here (``from stages import Reference``);
the flat module paths of mfm ≤ 0.1 (``from stages.register import register``,
``stages.pca``, ...) still import, as aliases of the modules' new homes.
"""
import importlib
import importlib.abc
import importlib.util
import sys

#: old flat module path -> its home now (kept importable for users' code)
MOVED = {f"stages.{m}": f"stages.{floor}.{m}" for floor, mods in {
    "geometry": ("mesh", "nearest", "rays", "surface", "icp", "procrustes"),
    "template": ("reference", "regions", "calibrate"),
    "registration": ("cleanup", "workcopy", "landmarks", "warp", "resample", "register"),
    "model": ("pca", "model_quality"),
    "qc": ("quality",),
}.items() for m in mods}

#: public name -> the module that defines it
_PUBLIC = {
    "Registration": "stages.registration.register",
    "RegistrationParams": "stages.registration.register",
    "find_landmarks": "stages.registration.landmarks",
    "Reference": "stages.template.reference",
    "prepare_reference": "stages.template.reference",
    "regions_from_reference": "stages.template.regions",
    "RegionalModel": "stages.model.pca",
    "ScanError": "stages.errors", "InputError": "stages.errors", "MfmError": "stages.errors",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name):
    """Public names on first use (importing ``stages`` stays cheap)."""
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'stages' has no attribute {name!r}")


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports an old flat path (:data:`MOVED`) as the module at its new home."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module):
        pass


if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
    sys.meta_path.append(_MovedFinder())
