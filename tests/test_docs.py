"""The documentation: docs/benchmarks.md and the README's figures match benchmarks/results/*.json,
the README stays short, and every relative link of README.md, CONTRIBUTING.md and docs/*.md
points at a file (and heading) that exists."""
import glob
import importlib.util
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _docs():
    return [os.path.join(ROOT, "README.md"), os.path.join(ROOT, "CONTRIBUTING.md"),
            *sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))]


def _generator():
    spec = importlib.util.spec_from_file_location("benchmarks_doc",
                                                  os.path.join(ROOT, "tools", "benchmarks_doc.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _anchors(path):
    """GitHub's heading anchors of a markdown file."""
    with open(path) as fh:
        text = FENCE.sub("", fh.read())
    gen = _generator()
    return {gen._anchor(m.group(1).strip()) for m in re.finditer(r"^#+\s+(.*)$", text, re.M)}


def test_benchmarks_doc_matches_the_json(capsys):
    assert _generator().main(["--check"]) == 0, capsys.readouterr().out


def test_check_fails_on_a_stale_figure(tmp_path, monkeypatch):
    gen = _generator()
    doc = tmp_path / "benchmarks.md"
    doc.write_text(gen.benchmarks_md().replace("| 50 / 50 |", "| 49 / 50 |", 1))
    readme = tmp_path / "README.md"
    with open(gen.README) as fh:
        readme.write_text(fh.read())
    monkeypatch.setattr(gen, "DOC", str(doc))
    monkeypatch.setattr(gen, "README", str(readme))
    assert gen.main(["--check"]) == 1
    assert gen.main([]) == 0 and gen.main(["--check"]) == 0
    assert "| 50 / 50 |" in doc.read_text()


def test_readme_is_short_and_keeps_the_two_commands():
    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    assert len(text.splitlines()) <= 250
    head = text[:1500]
    assert "&& mfm build" in head and "&& python -m pytest -q" in head


@pytest.mark.parametrize("path", _docs(), ids=lambda p: os.path.relpath(p, ROOT))
def test_relative_links_resolve(path):
    if not os.path.exists(path):
        pytest.fail(f"{os.path.relpath(path, ROOT)} is missing")
    with open(path) as fh:
        text = FENCE.sub("", fh.read())
    bad = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):        # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
        if not os.path.exists(dest):
            bad.append(f"{target} (no file)")
        elif anchor and dest.endswith(".md") and anchor not in _anchors(dest):
            bad.append(f"{target} (no such heading)")
    assert not bad, f"{os.path.relpath(path, ROOT)}: " + ", ".join(bad)
