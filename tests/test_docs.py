"""The docs site (mkdocs.yml, docs/) keeps up with the code: every module has an API page, every benchmark
result a page, every page a place in the nav. ``mkdocs build --strict`` (.ci/docs) checks the rest."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _nav_pages() -> set[str]:
    nav = (ROOT / "mkdocs.yml").read_text().split("\nnav:\n", 1)[1]  # the last top-level key
    return set(re.findall(r"^\s*- (?:[^\n]*: )?([\w./-]+\.md)\s*$", nav, re.M))


def test_every_public_module_has_an_api_page():
    rendered = set(re.findall(r"^::: (fdtorchrl[\w.]*)", "\n".join(p.read_text() for p in (DOCS / "reference").glob("*.md")), re.M))
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts) for p in (ROOT / "fdtorchrl").rglob("*.py")
               if not p.stem.startswith("_") and "static" not in p.parts}
    packages = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "fdtorchrl").rglob("__init__.py")}
    assert sorted((modules | packages) - rendered) == []


def test_every_benchmark_result_is_included_by_a_page():
    included = set(re.findall(r'--8<-- "benchmarks/results/([\w.-]+\.md)"', "\n".join(p.read_text() for p in DOCS.rglob("*.md"))))
    assert sorted({p.name for p in (ROOT / "benchmarks" / "results").glob("*.md")} - included) == []


def test_every_page_is_in_the_nav():
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    nav = _nav_pages()
    assert sorted(pages - nav) == [] and sorted(nav - pages) == []
