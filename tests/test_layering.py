"""The layering of DESIGN.md, checked on the source: which package may import which.

Every import statement of every module is read with ``ast`` (top-level and function-local imports alike), so a
lazy import inside a function cannot hide a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("qgait", "synth_data", "tracking", "control", "hand")
# The planning core may use, of the hand, only its mode vocabulary (what the hand can do, defined where the hand is).
HAND_VOCABULARY = "hand.modelq.modes"


def modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            rel = path.relative_to(REPO).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


def imports_of(path: Path) -> set[str]:
    """Every module named by an import statement in ``path`` (absolute imports; the project uses no others)."""
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import"
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def project_imports(path: Path) -> set[str]:
    return {m for m in imports_of(path) if m.split(".")[0] in PACKAGES}


def within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(source_prefix: str, allowed) -> list[str]:
    bad = []
    for name, path in modules().items():
        if within(name, source_prefix):
            bad += [f"{name} imports {m}" for m in sorted(project_imports(path)) if not allowed(m)]
    return bad


def test_qgait_helpers_import_no_project_package():
    assert violations("qgait", lambda m: within(m, "qgait")) == []


def test_synth_data_imports_none_of_the_others():
    assert violations("synth_data", lambda m: within(m, "synth_data") or within(m, "qgait")) == []


def test_tracking_imports_only_synth_data_and_helpers():
    assert violations("tracking", lambda m: m.split(".")[0] in ("tracking", "synth_data", "qgait")) == []


def test_hand_imports_no_tracking_or_control():
    assert violations("hand", lambda m: m.split(".")[0] not in ("tracking", "control")) == []


def test_control_core_imports_only_itself_helpers_and_the_mode_vocabulary():
    allowed = ("control.core", "qgait", HAND_VOCABULARY)
    assert violations("control.core", lambda m: any(within(m, a) for a in allowed)) == []


def test_nothing_imports_the_loop_but_its_clis_and_tests():
    """control.loop (the wiring) is imported by the control package's command modules only (and by tests)."""
    bad = []
    for name, path in modules().items():
        if within(name, "control.loop"):
            continue
        is_cli = name.count(".") == 1 and name.startswith("control.")  # control/<command>.py
        for m in project_imports(path):
            if within(m, "control.loop") and not is_cli:
                bad.append(f"{name} imports {m}")
    assert bad == []


def module_level_imports(path: Path) -> set[str]:
    """Project modules named by the module-level imports of ``path`` (TYPE_CHECKING blocks included: they state
    the dependency); imports inside functions are left out, since a lazy import may close a loop."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        for sub in ast.walk(node) if isinstance(node, ast.If) else [node]:
            if isinstance(sub, ast.ImportFrom) and sub.module:
                names |= {sub.module, *(f"{sub.module}.{a.name}" for a in sub.names)}
            elif isinstance(sub, ast.Import):
                names |= {a.name for a in sub.names}
    return {m for m in names if m.split(".")[0] in PACKAGES}


def test_no_import_circles():
    """No cycle among modules through module-level imports."""
    mods = modules()
    graph = {}
    for name, path in mods.items():
        # "from a.b import c" names a.b.c, which is either a module or a symbol of the module a.b
        targets = {m if m in mods else m.rsplit(".", 1)[0] for m in module_level_imports(path)}
        graph[name] = {m for m in targets if m in mods and m != name}
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == []


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_inits_hold_no_code(pkg):
    """Each package's __init__ is a docstring: importing a subpackage never pulls in its siblings."""
    for init in (REPO / pkg).rglob("__init__.py"):
        body = ast.parse(init.read_text()).body
        assert all(isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) for n in body), init
