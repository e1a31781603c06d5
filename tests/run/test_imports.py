"""The packages import only downward: no import cycle in ``mcpo_jax`` or ``envs_jax``, imports inside
functions included, and ``envs_jax`` never imports ``mcpo_jax``.

The graph is read from the source with ``ast`` (every ``import`` and ``from ... import`` anywhere in a
module, relative imports resolved), so an import hidden in a function to break a circle still counts.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("mcpo_jax", "envs_jax")


def modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the packages under ``root``."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports (``from pkg import sub`` counts as ``pkg.sub`` when ``sub`` is
    a module, else as ``pkg``)."""
    mods = modules(root)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                # "import a.b.c" imports a.b.c; keep the longest prefix that is one of our modules.
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    graph[name].add(t)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a list of modules (first == last), or ``None``."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycle() -> None:
    graph = import_graph(ROOT)
    assert len(graph) > 20 and "mcpo_jax.algo.update" in graph
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_envs_never_import_mcpo() -> None:
    graph = import_graph(ROOT)
    bad = {m: sorted(t for t in ts if t.startswith("mcpo_jax")) for m, ts in graph.items() if m.startswith("envs_jax")}
    assert not any(bad.values()), bad


def test_cycle_finder_finds_a_function_level_cycle(tmp_path: Path) -> None:
    """The check would catch the kind of circle that a function-level import hides."""
    pkg = tmp_path / "mcpo_jax"
    pkg.mkdir()
    (tmp_path / "envs_jax").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "cli.py").write_text("from mcpo_jax import bench\n")
    (pkg / "bench.py").write_text("def f():\n    from mcpo_jax.cli import main\n    return main\n")
    (pkg / "leaf.py").write_text("import numpy\n")
    cycle = find_cycle(import_graph(tmp_path))
    assert cycle is not None and set(cycle) == {"mcpo_jax.cli", "mcpo_jax.bench"}
    (pkg / "bench.py").write_text("def f():\n    from . import leaf\n    return leaf\n")
    assert find_cycle(import_graph(tmp_path)) is None
    assert import_graph(tmp_path)["mcpo_jax.bench"] == {"mcpo_jax.leaf"}


def test_the_layout_in_the_design_page_names_every_module() -> None:
    """docs/design.md's code layout lists every module of both packages, and no module that does not exist."""
    text = (ROOT / "docs" / "design.md").read_text()
    block = text[text.index("## Code layout"):].split("```")[1]
    listed, folders = set(), []
    for line in block.splitlines():
        name = line.split()[0] if line.strip() else ""
        if not name.endswith((".py", "/")):
            continue
        depth = (len(line) - len(line.lstrip())) // 2
        folders = folders[:depth]
        if name.endswith("/"):
            folders.append(name.rstrip("/"))
        else:
            listed.add("/".join([*folders, name]))
    files = {str(p.relative_to(ROOT)) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
             if p.name != "__init__.py" or p.parent.name == "bench" or p.parent.name in PACKAGES}
    assert files - listed == set(), sorted(files - listed)
    assert listed - files == set(), sorted(listed - files)


#: The rooms of the house, lowest first (docs/design.md): a module imports only from its own room or below.
LAYERS = ("envs_jax", "mcpo_jax.atomic", "mcpo_jax.config", "mcpo_jax.algo", "mcpo_jax.runner", "mcpo_jax.report",
          "mcpo_jax.experiments", "mcpo_jax.bench", "mcpo_jax.cli_parser", "mcpo_jax.cli")


def _layer(module: str) -> int | None:
    found = [i for i, room in enumerate(LAYERS) if module == room or module.startswith(room + ".")]
    return found[-1] if found else None


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``module -> target`` for every import of a higher room than the module's own."""
    return sorted(f"{m} -> {t}" for m, targets in graph.items() for t in targets
                  if _layer(m) is not None and _layer(t) is not None and _layer(t) > _layer(m))


def test_imports_point_downward_through_the_rooms() -> None:
    graph = import_graph(ROOT)
    unplaced = sorted(m for m in graph if _layer(m) is None and m not in PACKAGES)
    assert unplaced == [], unplaced  # every module is in a room
    assert upward_imports(graph) == []


def test_upward_imports_are_found(tmp_path: Path) -> None:
    """The check catches an algorithm module that imports the runner, even inside a function."""
    for pkg in ("mcpo_jax", "mcpo_jax/algo", "mcpo_jax/runner", "envs_jax"):
        (tmp_path / pkg).mkdir(parents=True)
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "mcpo_jax/runner/loop.py").write_text("from mcpo_jax.algo import update\n")
    (tmp_path / "mcpo_jax/algo/update.py").write_text("def f():\n    from mcpo_jax.runner import loop\n")
    assert upward_imports(import_graph(tmp_path)) == ["mcpo_jax.algo.update -> mcpo_jax.runner.loop"]
