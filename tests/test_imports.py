"""The lazy-import policy of pipeline/ (CONTRIBUTING.md, "Imports at the top"; issue 26
item 5): the project's modules, the standard library, numpy, scipy, yaml and click are
imported at the top of the module; an import inside a function is of a heavy third-party
library of :data:`HEAVY`, and says why in a ``# lazy: <reason>`` comment on its line.
Anything else deferred carries a ``# lazy:`` comment naming the heavy library it keeps
out of a light command (``mfm status``, ``mfm --help``) or the import circle it breaks.
The one file-wide exception is the stage table (its adapters import their stage, so
reading the table loads no method).

The light commands stay light: checked by what they import, not by timing."""
import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: heavy third-party libraries that may be imported inside a function (with a reason)
HEAVY = {"matplotlib", "dask", "distributed", "zarr", "pandas", "pyarrow", "trimesh", "PIL",
         "fsspec", "tqdm", "threadpoolctl", "pymeshlab", "igl"}
#: the stage table's adapters import their stage inside the adapter, on purpose
EXEMPT = {"pipeline/stagetable.py"}
#: what a `# lazy:` reason of a deferred project / standard-library module must name: the
#: heavy library it keeps out of a light command, or the import circle it breaks
NAMED = HEAVY | {"numpy", "scipy", "asyncio", "circle"}


def _deferred(path):
    """(line, statement, top-level module or "." for a relative import, the reason of its
    `# lazy: <reason>` comment or None) of every import inside a function of ``path``."""
    src = path.read_text()
    lines = src.splitlines()
    out = []

    def walk(node, in_function):
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                       ast.Lambda))
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                if isinstance(child, ast.ImportFrom):
                    top = "." if child.level else child.module.split(".")[0]
                else:
                    top = child.names[0].name.split(".")[0]
                text = " ".join(lines[child.lineno - 1:child.end_lineno])
                reason = text.partition("# lazy:")[2].strip() if "# lazy:" in text else None
                out.append((child.lineno, ast.unparse(child), top, reason or None))
            walk(child, inside)

    walk(ast.parse(src), False)
    return out


def _files():
    for p in sorted((ROOT / "pipeline").rglob("*.py")):
        rel = p.relative_to(ROOT).as_posix()
        if rel not in EXEMPT:
            yield rel, p


def _names_what_it_avoids(reason):
    words = set(reason.replace(",", " ").replace(";", " ").replace("(", " ").split())
    return bool(words & NAMED)


def test_deferred_imports_are_heavy_libraries_or_say_which_they_avoid():
    bad = []
    for rel, p in _files():
        for line, stmt, top, reason in _deferred(p):
            if top in HEAVY:
                continue
            if reason is None or not _names_what_it_avoids(reason):
                bad.append(f"{rel}:{line}: {stmt}" + (f"  # lazy: {reason}" if reason else ""))
    assert not bad, ("imports inside functions that belong at the top of the module (a "
                     "deferral needs `# lazy: <the heavy library it avoids, or circle>`):\n"
                     + "\n".join(bad))


def test_every_deferred_heavy_import_says_why():
    bad = [f"{rel}:{line}: {stmt}" for rel, p in _files()
           for line, stmt, top, reason in _deferred(p) if top in HEAVY and not reason]
    assert not bad, "deferred imports without a `# lazy: <reason>` comment:\n" + "\n".join(bad)


def test_the_check_sees_a_deferred_project_import(tmp_path):
    """The walk finds imports nested in methods and closures, and reads the comment."""
    f = tmp_path / "m.py"
    f.write_text("import os\n\nclass A:\n    def f(self):\n        def g():\n"
                 "            from pipeline import store\n"
                 "        import zarr  # lazy: zarr, `mfm status` runs without it\n"
                 "        import pandas\n")
    found = [(line, top, reason) for line, _, top, reason in _deferred(f)]
    assert found == [(6, "pipeline", None), (7, "zarr", "zarr, `mfm status` runs without it"),
                     (8, "pandas", None)]
    assert _names_what_it_avoids("catalog -> scipy (1 s), not for --store")
    assert not _names_what_it_avoids("only when the catalog asks for it")


def test_stage_table_defers_only_its_stages():
    """The file-wide exception stays narrow: the stage table defers the method (stages.*)
    and the scan readers of pipeline.io, nothing else."""
    for line, stmt, top, _ in _deferred(ROOT / "pipeline/stagetable.py"):
        assert top in ("stages", ".") or top in HEAVY, f"stagetable.py:{line}: {stmt}"


def _loaded(code, prefixes):
    """Top-level names of ``prefixes`` found in sys.modules after running ``code``."""
    probe = (f"import sys\n{code}\n"
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(prefixes)!r}))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_help_and_status_stay_light():
    """`mfm --help` and loading `mfm status` import neither numpy nor any heavy library;
    reading a store's status loads numpy but no zarr, fsspec, scipy, dask or pandas
    (nor asyncio: ~0.1 s)."""
    light = HEAVY | {"numpy", "scipy", "yaml", "asyncio"}
    assert _loaded("import pipeline.cli, pipeline.cmd_status", light) == "[]"
    assert _loaded("import pipeline.status, pipeline.store", HEAVY | {"scipy", "asyncio"}) \
        == "[]"
