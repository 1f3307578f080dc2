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
    0: ("fdtorchrl", "fdtorchrl.keys", "fdtorchrl.limits", "fdtorchrl.bounds", "fdtorchrl.io", "fdtorchrl.registry", "fdtorchrl.randomness", "fdtorchrl.devices", "fdtorchrl.logs",
        "fdtorchrl.workers"),
    1: ("fdtorchrl.modules", "fdtorchrl.objectives", "fdtorchrl.observations", "fdtorchrl.checkpoints", "fdtorchrl.data.chunks", "fdtorchrl.data.memmap",
        "fdtorchrl.data.storage", "fdtorchrl.data.validation", "fdtorchrl.data.corrections", "fdtorchrl.data.steps"),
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


def test_from_session_create_a_config_climbs_back_up_at_most_three_times(tmp_path):
    """The way downhill: tracing ``Session.create`` (every call between the package's modules), the
    distinct calls from a module to one on a higher floor number at most 3 (a lower floor calling
    back into a component handed to it, e.g. ``randomness.generators`` asking an operator for its
    generators)."""
    import sys

    from conftest import LinearFieldPolicy
    from user_env import GoalOperator, PointEnv

    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.session import Session

    def package_module(frame):
        name = frame.f_globals.get("__name__", "")
        return name if name == "fdtorchrl" or name.startswith("fdtorchrl.") else None

    climbs, rooms = set(), set()

    def profile(frame, event, arg):
        callee = package_module(frame) if event == "call" else None
        if callee is None:
            return
        rooms.add(callee)
        caller = frame.f_back
        while caller is not None and package_module(caller) is None:
            caller = caller.f_back
        if caller is not None and floor(callee) > floor(package_module(caller)):
            climbs.add((package_module(caller), callee, frame.f_code.co_name))

    cfg = ExperimentConfig(task="point", episodes=1, eval_every=1, eval_episodes=1, max_episode_steps=4, run_dir=str(tmp_path / "run"), progress=False,
                           logger="", eval_in_background=False, updates_per_episode=1, batch_size=4, algo={"hidden": 8, "successful_only": False})
    sys.setprofile(profile)
    try:
        session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=GoalOperator())
    finally:
        sys.setprofile(None)
    session.close()
    assert len(rooms) > 10  # the trace saw the way (the session, the experiment, the algorithm, the envs, ...)
    assert len(climbs) <= 3, sorted(climbs)
