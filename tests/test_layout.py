"""The package's layout: the layers import one way, with no cycle, and the core never imports the viewer."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "rhalc_viz"
LAYERS = ("threads", "car", "files", "track", "models", "control", "sim", "experiments", "viewer", "cli")
"""Bottom to top: a module may import only from its own layer or the layers below it."""
CORE = ("threads", "car", "files", "track", "models", "control", "sim", "experiments")


def _module(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The rhalc_viz modules `path` imports at run time (at any depth of the file), as dotted names."""
    here = _module(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    tree = ast.parse(path.read_text())
    for block in ast.walk(tree):  # imports for type checkers only do not run
        if isinstance(block, ast.If) and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            block.body = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            out.update(f"{target}.{a.name}" for a in node.names)
            if node.module:
                out.add(target)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    modules = {_module(p) for p in PACKAGE.rglob("*.py")}
    mine = _module(path)
    return {m for m in out if m in modules and m != mine and not mine.startswith(m + ".")}  # not its own packages


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_layers_import_downwards_only_and_without_cycles():
    graph = {_module(p): _imports(p) for p in PACKAGE.rglob("*.py")}
    for module, targets in graph.items():
        layer = _layer(module)
        if layer == "__init__":
            continue
        assert layer in LAYERS, f"{module} is in no layer; add its folder to LAYERS"
        for target in targets:
            if _layer(target) != "__init__":
                assert LAYERS.index(_layer(target)) <= LAYERS.index(layer), f"{module} imports {target} (upwards)"
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:  # depth-first search for a back edge
        state[m] = 1
        for t in graph[m]:
            if _layer(t) == "__init__":
                continue
            assert state.get(t) != 1, "import cycle: " + " -> ".join(stack + [m, t])
            if t not in state:
                visit(t, stack + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def test_core_does_not_import_the_viewer():
    code = (
        "import sys, importlib\n"
        f"for name in {[f'rhalc_viz.{c}' for c in CORE] + ['rhalc_viz', 'rhalc_viz.cli']!r}:\n"
        "    importlib.import_module(name)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] == 'viser' or m.startswith('rhalc_viz.viewer')]\n"
        "assert not bad, f'the core imported {bad}'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
