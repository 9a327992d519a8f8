"""The package's import graph, read from the source: no module imports, at its top level, one that
imports it back (so any module imports on its own, in any order)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "vtfset"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def top_level_imports() -> dict[str, set[str]]:
    """Each module's imports of other vtfset modules at its top level (not inside functions, which
    run later, nor under TYPE_CHECKING)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else [])) if node.level else node.module
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in modules else module for a in node.names]
            else:
                continue
            found |= {t for t in targets if t in modules and t != name}
        graph[name] = found
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_reader_finds_a_cycle_when_there_is_one():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = top_level_imports()
    assert "vtfset.runner.stage" in graph["vtfset.runner"] and "vtfset.qa.flag" in graph["vtfset.stages.crop"]


def test_no_module_imports_one_that_imports_it_back():
    assert cycles(top_level_imports()) == []


# The layers of docs/architecture.md ("Layers"), bottom up: a module imports only its own layer
# and those below, at its top level or inside a function.
LAYERS = (
    ("foundation", {"vtfset", "settings", "atomic", "workspace", "geometry", "manifest", "lazy", "extras"}),
    ("domain", {"config", "pose", "smoothing", "media", "face", "heads", "packs", "encoder", "fit", "qa", "dataset",
                "synth", "trainer"}),
    ("runner", {"runner"}),
    ("stages", {"stages"}),
    ("recipe", {"recipe"}),
    ("commands", {"cli", "bench", "entry"}),
)


def layer(module: str) -> int:
    part = module.split(".")[1] if "." in module else module
    return next(i for i, (_, names) in enumerate(LAYERS) if part in names)


def all_imports() -> dict[str, set[str]]:
    """Each module's imports of other vtfset modules anywhere in it (function-level ones too)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
                found.add(".".join(base + ([node.module] if node.module else [])) if node.level else node.module)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_every_module_has_a_layer_and_imports_none_above_it():
    upward = sorted((name, target) for name, targets in all_imports().items() for target in targets
                    if layer(target) > layer(name))
    assert upward == []
    assert layer("vtfset.recipe") > layer("vtfset.stages.fit") > layer("vtfset.runner.plan") > layer("vtfset.qa.flag")
