"""The house rules a newcomer relies on, checked on clfnet/ itself: every function readable in one
screen (at most 60 lines), every module in one sitting (at most 500), and the imports going one
way (no module imports, even inside a function, a module that imports it back)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "clfnet"
MAX_FUNCTION_LINES, MAX_MODULE_LINES = 60, 500


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def test_no_function_over_60_lines_and_no_module_over_500():
    long = []
    for name, path in modules().items():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{name}.{node.name}: {length} lines")
    assert long == []


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The clfnet modules ``name`` imports anywhere in its file (a package's ``__init__`` included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        found |= {t for t in targets if t in known and t != name}
    return found


def test_no_import_circle_in_clfnet():
    found = modules()
    graph = {name: imports_of(name, path, set(found)) for name, path in found.items()}

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            here = todo.pop()
            if here == goal:
                return True
            if here not in seen:
                seen.add(here)
                todo += graph[here]
        return False

    circles = sorted(f"{a} <-> {b}" for a in graph for b in graph[a] if a < b and reaches(b, a))
    assert circles == []


def test_the_checks_find_what_they_look_for(tmp_path):
    """The circle test sees a circle through a function-level import."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("def f():\n    from pkg import b\n")
    (tmp_path / "pkg" / "b.py").write_text("from pkg.a import f\n")
    known = {"pkg.a", "pkg.b"}
    assert imports_of("pkg.a", tmp_path / "pkg" / "a.py", known) == {"pkg.b"}
    assert imports_of("pkg.b", tmp_path / "pkg" / "b.py", known) == {"pkg.a"}
