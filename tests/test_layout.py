"""The structure of the tree (issue 26): stages/ in floors with no arrow back up and no
import circle, stages/ independent of pipeline/ and data_synth/, short functions, and
the stage names written once."""
import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
#: floor of each part of stages/ (a module may import its own floor and those below)
FLOORS = {"errors": 0, "params": 0, "geometry": 1, "template": 2, "registration": 3,
          "model": 4, "qc": 5, "applications": 6}


def _modules(pkg="stages"):
    """{dotted module name: path} under ``pkg``."""
    out = {}
    for p in sorted((ROOT / pkg).rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name, path):
    """Dotted names imported anywhere in the module (module level and in functions)."""
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            out.update(a.name for a in n.names)
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = pkg.split(".")
                base = base[:len(base) - (n.level - 1)]
                mod = ".".join(base + ([n.module] if n.module else []))
            else:
                mod = n.module
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in n.names)   # `from pkg import module`
    return out


def _floor(name):
    parts = name.split(".")
    return FLOORS.get(parts[1]) if len(parts) > 1 else None


def test_stages_floors_point_only_down_and_never_at_pipeline():
    mods = _modules()
    bad = []
    for name, path in mods.items():
        own = _floor(name)
        for imp in _imports(name, path):
            top = imp.split(".")[0]
            if top in ("pipeline", "data_synth"):
                bad.append(f"{name} imports {imp}")
            elif top == "stages" and imp in mods and own is not None:
                f = _floor(imp)
                if f is not None and f > own:
                    bad.append(f"{name} (floor {own}) imports {imp} (floor {f})")
    assert not bad, "\n".join(bad)


def test_no_import_circle_in_stages_or_pipeline():
    for pkg in ("stages", "pipeline"):
        mods = _modules(pkg)
        graph = {m: {i for i in _imports(m, p) if i in mods and i != m and
                     not m.startswith(i + ".")} for m, p in mods.items()}
        # a package's __init__ re-exporting its own modules is not a circle
        graph = {m: {i for i in deps if not i.startswith(m + ".")} for m, deps in graph.items()}
        index, low, stack, on, cycles = {}, {}, [], set(), []

        def visit(v, counter=[0]):
            index[v] = low[v] = counter[0]
            counter[0] += 1
            stack.append(v)
            on.add(v)
            for w in graph[v]:
                if w not in index:
                    visit(w)
                    low[v] = min(low[v], low[w])
                elif w in on:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    cycles.append(sorted(comp))

        for v in graph:
            if v not in index:
                visit(v)
        assert not cycles, f"{pkg}: import circles {cycles}"


def test_no_function_in_stages_over_120_lines():
    long = []
    for name, path in _modules().items():
        for n in ast.walk(ast.parse(path.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if n.end_lineno - n.lineno + 1 > 120:
                    long.append(f"{name}.{n.name}: {n.end_lineno - n.lineno + 1} lines")
    assert not long, "\n".join(long)


def test_stage_names_are_written_once():
    """The registration stages' names appear as a literal list only in the stage table."""
    pattern = re.compile(r"""["']cleanup["'],\s*["']landmarks["'],\s*["']warp["'],\s*["']resample""")
    hits = [str(p.relative_to(ROOT)) for pkg in ("stages", "pipeline")
            for p in (ROOT / pkg).rglob("*.py") if pattern.search(p.read_text())]
    assert hits == [], hits
