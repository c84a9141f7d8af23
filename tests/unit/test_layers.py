"""The floors, arrows down only: mac/ (the CLI) -> benchmarks/ -> services/* -> common/.

Inside common/: the pure agent (common/agent) touches no bus, no runtime, no runner; the local runner
(common/local) no bus and no runtime; nothing in the library imports the CLI. Read from the sources'
import statements (module level and inside functions alike), so a lazy import that breaks the rule is
caught too, and the module graph is checked for circles.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FLOORS = ("common", "services", "benchmarks", "mac")  # bottom to top
TOPS = set(FLOORS)


def _imports(path: Path, root: Path = ROOT) -> set[str]:
    """Dotted names of every module `path` imports (relative imports resolved against its package)."""
    tree = ast.parse(path.read_text(), str(path))
    package = path.relative_to(root).with_suffix("").parts[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                out.add(".".join((*base, node.module)) if node.module else ".".join(base))
            elif node.module:
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def _sources(top: str) -> list[Path]:
    return sorted(p for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


ALL = [p for top in FLOORS for p in _sources(top)]
MODULES = {_module(p): p for p in ALL}


def _own_modules(path: Path) -> set[str]:
    """The project modules `path` imports (names resolved to modules that exist)."""
    return {m for m in _imports(path) if m in MODULES and m != _module(path)}


@pytest.mark.parametrize("path", ALL, ids=lambda p: str(p.relative_to(ROOT)))
def test_arrows_point_down_only(path):
    floor = FLOORS.index(path.relative_to(ROOT).parts[0])
    up = {m for m in _imports(path) if m.split(".")[0] in TOPS and FLOORS.index(m.split(".")[0]) > floor}
    assert not up, f"{path.relative_to(ROOT)} imports {sorted(up)}: an arrow back up"


@pytest.mark.parametrize("path", _sources("services"), ids=lambda p: str(p.relative_to(ROOT)))
def test_a_service_imports_common_and_itself_only(path):
    own = path.relative_to(ROOT).parts[1] if len(path.relative_to(ROOT).parts) > 2 else None
    bad = {m for m in _imports(path)
           if m.split(".")[0] == "services" and len(m.split(".")) > 1 and m.split(".")[1] != own}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: a service never imports another one"


BUS_SIDE = ("zenoh", "common.wire", "common.service", "common.stats", "common.runtime")


@pytest.mark.parametrize("path", _sources("common/agent"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_agent_is_pure(path):
    """No bus, no runtime, no runner, no files of a run: the agent is what both runners share."""
    bad = {m for m in _imports(path)
           if any(m == b or m.startswith(b + ".") for b in (*BUS_SIDE, "common.local", "common.persist"))}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: common/agent is pure"


@pytest.mark.parametrize("path", _sources("common/local"), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_local_runner_has_no_bus(path):
    bus_side = (*BUS_SIDE[:-1], "common.runtime.supervisor")  # it may read run files (runlock.pid_alive)
    bad = {m for m in _imports(path) if any(m == b or m.startswith(b + ".") for b in bus_side)}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: the local runner is one process, no bus"


def test_no_import_circle():
    graph = {m: _own_modules(p) for m, p in MODULES.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def _env_steppers(path: Path) -> list[str]:
    """The `<env>.step(...)` calls in a file: a `.step` call on anything whose source names an env."""
    tree = ast.parse(path.read_text(), str(path))
    return [ast.unparse(n.func) for n in ast.walk(tree)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "step"
            and ("env" in ast.unparse(n.func.value).lower() or ast.unparse(n.func.value) == "e")]


def test_env_stepping_lives_in_two_library_files():
    """Only the actor core and evaluation step an env in the library (the simulator itself aside)."""
    steppers = sorted(str(p.relative_to(ROOT)) for top in ("common", "services") for p in _sources(top)
                      if "sim" not in p.relative_to(ROOT).parts and _env_steppers(p))
    assert steppers == ["common/agent/actor.py", "common/agent/evaluate.py"], steppers


def test_the_stepping_check_sees_an_env_loop(tmp_path):
    probe = tmp_path / "loop.py"
    probe.write_text("for e in envs:\n    e.step(a)\nself.envs[i].step(a)\ncore.step()\n")
    assert sorted(_env_steppers(probe)) == ["e.step", "self.envs[i].step"]


def test_the_rule_checker_sees_a_violation(tmp_path):
    """The checker itself: a lazy import inside a function and a relative import are both found."""
    (tmp_path / "common").mkdir()
    probe = tmp_path / "common" / "probe.py"
    probe.write_text("def f():\n    from services.actor import core\n    from . import bus\n")
    mods = _imports(probe, tmp_path)
    assert "services.actor" in mods and "common" in mods
