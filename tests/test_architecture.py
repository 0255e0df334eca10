"""The package map of docs/development.md holds: every import points down, no module circles.

The allowed arrows are read from the table between the ``<!-- import-map -->`` markers, so the
map a reader sees is the map that is enforced. Imports inside functions count too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "gcs_magcal"
MODEL = ("calibration", "attitude", "geomag", "errors", "numbers")


def _import_map() -> dict[str, set[str]]:
    text = (ROOT / "docs" / "development.md").read_text()
    _, table, _ = text.split("<!-- import-map -->")
    allowed: dict[str, set[str]] = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        unit = cells[0].strip("`").rstrip("/")
        names = {n.strip() for n in cells[2].split(",") if n.strip()}
        if "model" in names:
            names = (names - {"model"}) | set(MODEL)
        allowed[unit] = names
    return allowed


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The gcs_magcal modules ``name`` imports (``from pkg import sub`` names the submodule)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(base)
    return {m for m in found if m in modules and m != name}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "gcs_magcal"


def test_every_import_follows_the_package_map():
    allowed = _import_map()
    modules = _modules()
    units = {_unit(m) for m in modules}
    assert units <= set(allowed), f"packages missing from the map in docs/development.md: {units - set(allowed)}"
    wrong = []
    for name, path in sorted(modules.items()):
        for target in sorted(_imports(name, path, modules)):
            a, b = _unit(name), _unit(target)
            if a != b and b not in allowed[a]:
                wrong.append(f"{name} imports {target} ({a} may import only: {', '.join(sorted(allowed[a]))})")
    assert not wrong, "arrows the map does not allow:\n" + "\n".join(wrong)


def test_no_module_imports_itself_round_a_circle():
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    # a package's __init__ importing its own submodules is how a package names its API, not a circle
    for name in graph:
        graph[name] = {t for t in graph[name] if not (modules[name].name == "__init__.py" and t.startswith(name + "."))}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, f"modules that import each other round a circle: {circles}"


def test_the_map_names_only_packages_that_exist():
    allowed = _import_map()
    units = {_unit(m) for m in _modules()}
    assert set(allowed) == units, set(allowed) ^ units
    for unit, names in allowed.items():
        assert names <= set(allowed), f"{unit} names unknown packages {names - set(allowed)}"
    assert re.search(r"python -m gcs_magcal", (ROOT / "docs" / "development.md").read_text())


def test_python_dash_m_is_the_command_line():
    import subprocess
    import sys

    by_module = subprocess.run([sys.executable, "-m", "gcs_magcal", "--help"], capture_output=True, text=True,
                               timeout=60, check=False)
    from gcs_magcal.cli import build_parser

    assert by_module.returncode == 0, by_module.stderr
    assert by_module.stdout.split()[:2] == build_parser([]).format_help().split()[:2]
    assert "replay" in by_module.stdout and "calibrate" in by_module.stdout
