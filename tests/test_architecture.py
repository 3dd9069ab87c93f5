"""House rules of the source tree: who imports whom, no import cycles, modules of a readable size."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geosem_common", "sim", "model", "geosem_cli")
MAX_LINES = 450  # per module in model/, sim/ and geosem_cli/


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Project modules imported anywhere in the file (inside functions too)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {n: _imports(n, p, set(mods)) for n, p in mods.items()}


def test_packages_import_only_downwards():
    allowed = {"geosem_common": {"geosem_common"}, "sim": {"sim", "geosem_common"},
               "model": {"model", "geosem_common"}, "geosem_cli": set(PACKAGES)}
    bad = [f"{m} imports {d}" for m, deps in _graph().items() for d in deps
           if d.split(".")[0] not in allowed[m.split(".")[0]]]
    assert not bad, bad


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles of a module graph, each as the path that closes on itself."""
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        for d in sorted(edges.get(m, ())):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    return cycles


def test_no_import_cycles():
    # a package's __init__ importing its own submodules is how packages re-export, not a cycle
    edges = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in _graph().items()}
    assert not find_cycles(edges)


def test_modules_stay_readable():
    long = {str(p.relative_to(ROOT)): n for name, p in _modules().items()
            if name.split(".")[0] in ("model", "sim", "geosem_cli")
            and (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_the_checks_can_fail(tmp_path):
    # two modules importing each other (one inside a function) are found and reported as a cycle
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("import b\n")
    b.write_text("def f():\n    from a import x\n")
    edges = {"a": _imports("a", a, {"a", "b"}), "b": _imports("b", b, {"a", "b"})}
    assert edges == {"a": {"b"}, "b": {"a"}}
    assert find_cycles(edges) == [["a", "b", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
