"""The package reads as layers: no import cycle between files, and no import from a lower layer to a higher one.

The layers are those of the README's Layout section. Every ``import`` counts, also those inside functions
(they run as soon as the function does) — except under ``if TYPE_CHECKING:``, which never runs.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "gaft"

# (layer, module prefixes); a module belongs to the most specific prefix
LAYERS = [
    (1, ("gaft.version", "gaft.errors", "gaft.registry", "gaft.io", "gaft.records", "gaft.camera", "gaft.backbone",
        "gaft.reproducibility", "gaft.config_files")),
    (2, ("gaft.adapters", "gaft.priors", "gaft.heads")),
    (3, ("gaft.data", "gaft.evaluation", "gaft.deploy")),
    (4, ("gaft.modules",)),
    (5, ("gaft.pipelines",)),
    # the package itself is the public face (``from gaft import HazardDetector``): nothing inside imports it
    (6, ("gaft", "gaft.cli", "gaft.commands", "gaft.__main__", "gaft.demo")),
]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def layer_of(module: str) -> int:
    best, layer = -1, None
    for number, prefixes in LAYERS:
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, layer = len(prefix), number
    assert layer is not None, f"{module} is in no layer of the README's Layout section; add it to LAYERS"
    return layer


def _resolve(name: str) -> str | None:
    """The gaft module a dotted import name refers to (``gaft.a.b.Name`` → ``gaft.a.b``)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _runtime_nodes(tree: ast.AST):
    """Import nodes outside ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def imports_of(module: str) -> set[str]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [f"{base}.{alias.name}" for alias in node.names] or [base]
        for name in names:
            target = _resolve(name) if name.startswith("gaft") else None
            # a package importing its own submodules (its public names) is not a dependency between rooms
            if target and target != module and not (path.name == "__init__.py" and target.startswith(module + ".")):
                found.add(target)
    return found


GRAPH = {m: imports_of(m) for m in MODULES}


def test_no_import_goes_up_a_layer():
    upward = [f"{src} (layer {layer_of(src)}) imports {dst} (layer {layer_of(dst)})"
              for src, targets in sorted(GRAPH.items()) for dst in sorted(targets) if layer_of(dst) > layer_of(src)]
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_import_cycle_between_files():
    # Tarjan's strongly connected components: any component with two or more files is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_walk_sees_imports():
    # the checks above are only as good as the import walk: it must see both kinds of import
    assert "gaft.evaluation.protocol" in GRAPH["gaft.pipelines.hazard"]
    assert "gaft.io" in GRAPH["gaft.evaluation.protocol"]
    assert layer_of("gaft.backbone.vit") == 1 and layer_of("gaft.pipelines.study") == 5
    assert layer_of("gaft") == 6 and layer_of("gaft.version") == 1
