"""The package's layering (docs/architecture.md): no import circle, and no import from a higher floor.

Every ``fdtorchrl`` import in every module counts, the ones inside functions too (only
``if TYPE_CHECKING:`` blocks are left out): a lazy import is still a dependency.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "fdtorchrl"

#: floor -> the modules on it, by dotted prefix (a package's prefix covers its submodules).
FLOORS = {
    0: ("fdtorchrl", "fdtorchrl.keys", "fdtorchrl.limits", "fdtorchrl.io", "fdtorchrl.registry", "fdtorchrl.randomness", "fdtorchrl.devices", "fdtorchrl.logs",
        "fdtorchrl.workers"),
    1: ("fdtorchrl.modules", "fdtorchrl.objectives", "fdtorchrl.observations", "fdtorchrl.checkpoints", "fdtorchrl.data.chunks", "fdtorchrl.data.memmap",
        "fdtorchrl.data.storage", "fdtorchrl.data.validation", "fdtorchrl.data.corrections"),
    2: ("fdtorchrl.policies", "fdtorchrl.inversion", "fdtorchrl.data", "fdtorchrl.envs", "fdtorchrl.operators"),
    3: ("fdtorchrl.algorithms", "fdtorchrl.pretrain", "fdtorchrl.collection", "fdtorchrl.evaluation", "fdtorchrl.testing"),
    4: ("fdtorchrl.experiment", "fdtorchrl.generalist"),
    5: ("fdtorchrl.session", "fdtorchrl.runs"),
    6: ("fdtorchrl.cli", "fdtorchrl.console"),
}


def modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def floor(module: str) -> int:
    """The floor of ``module``: that of the longest prefix naming it in :data:`FLOORS` (``"fdtorchrl"`` names only the package's ``__init__``)."""
    best = max(((len(p), f) for f, prefixes in FLOORS.items() for p in prefixes
                if module == p or (p != "fdtorchrl" and module.startswith(p + "."))), default=None)  # the package's __init__ alone
    if best is None:
        raise LookupError(f"{module} is on no floor: add it to FLOORS here and to docs/architecture.md")
    return best[1]


def imports(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The package's modules that ``module`` imports (resolved to the longest known module name)."""
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else [])) if node.level else node.module or ""
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {m: imports(m, p, known) for m, p in known.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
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
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_every_module_is_on_a_floor():
    for module in modules():
        floor(module)


def test_the_package_has_no_import_circle():
    assert cycles(graph()) == []


def test_no_module_imports_from_a_floor_above_its_own():
    upward = sorted(f"{m} (floor {floor(m)}) imports {t} (floor {floor(t)})" for m, targets in graph().items() for t in targets if floor(t) > floor(m))
    assert upward == []


def test_the_checks_catch_a_circle_and_an_upward_import(tmp_path):
    """The checks themselves: a circle of two modules is found, and so is an import from a higher floor."""
    assert cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    known = {"fdtorchrl.io": tmp_path / "io.py", "fdtorchrl.session": tmp_path / "session.py"}
    known["fdtorchrl.io"].write_text("def f():\n    from fdtorchrl.session import Session\n")
    assert imports("fdtorchrl.io", known["fdtorchrl.io"], known) == {"fdtorchrl.session"}
    assert floor("fdtorchrl.session") > floor("fdtorchrl.io")
    with pytest.raises(LookupError, match="fdtorchrl.new_module is on no floor"):
        floor("fdtorchrl.new_module")


def test_the_architecture_document_names_every_floor():
    text = (ROOT / "docs" / "architecture.md").read_text()
    missing = [p for prefixes in FLOORS.values() for p in prefixes if f"`{p.removeprefix('fdtorchrl.') if p != 'fdtorchrl' else p}`" not in text]
    assert missing == [], f"docs/architecture.md does not name {missing}"


@pytest.mark.parametrize("module", ["fdtorchrl.io", "fdtorchrl.registry", "fdtorchrl.keys", "fdtorchrl.limits"])
def test_the_ground_floor_imports_only_the_ground_floor(module):
    assert {t for t in graph()[module] if floor(t) > 0} == set()
