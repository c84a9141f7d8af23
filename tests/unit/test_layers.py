"""The three floors, arrows down only: front door (mac/, benchmarks/) -> services/* -> common/.

Read from the sources' import statements (module level and inside functions alike), so a lazy import that
breaks the rule is caught too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FRONT = ("mac", "benchmarks")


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
    return out


def _sources(top: str) -> list[Path]:
    return sorted(p for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("path", _sources("common"), ids=lambda p: str(p.relative_to(ROOT)))
def test_common_imports_no_service_and_no_front_door(path):
    bad = {m for m in _imports(path) if m.split(".")[0] in ("services", *FRONT)}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: common/ is the bottom floor"


@pytest.mark.parametrize("path", _sources("services"), ids=lambda p: str(p.relative_to(ROOT)))
def test_a_service_imports_common_and_itself_only(path):
    own = path.relative_to(ROOT).parts[1] if len(path.relative_to(ROOT).parts) > 2 else None
    bad = set()
    for m in _imports(path):
        parts = m.split(".")
        if parts[0] in FRONT:
            bad.add(m)
        elif parts[0] == "services" and len(parts) > 1 and parts[1] != own:
            bad.add(m)
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}: a service never imports another one"


def test_the_actor_core_is_pure():
    mods = _imports(ROOT / "services" / "actor" / "core.py")
    bus_side = {m for m in mods if m.split(".")[0] == "zenoh" or m in ("common.bus", "common.service")}
    assert not bus_side, f"services/actor/core.py must not touch the bus: {sorted(bus_side)}"


def test_the_rule_checker_sees_a_violation(tmp_path):
    """The checker itself: a lazy import inside a function and a relative import are both found."""
    (tmp_path / "common").mkdir()
    probe = tmp_path / "common" / "probe.py"
    probe.write_text("def f():\n    from services.actor import core\n    from . import bus\n")
    mods = _imports(probe, tmp_path)
    assert "services.actor" in mods and "common" in mods
