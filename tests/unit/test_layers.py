"""The layering of docs/architecture.md holds in src/fasa: a module imports only from its own layer or the layers
below it, and the imports among modules hold no cycle (imports inside functions and under TYPE_CHECKING count)."""

import ast
from itertools import pairwise
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"

LAYERS = [  # bottom first; a module's layer is the first whose prefixes match it (docs/architecture.md's rows)
    ("core", ["fasa.config", "fasa.controller", "fasa.feedback", "fasa.io", "fasa.errors", "fasa.standardize",
              "fasa.paths", "fasa.provenance"]),
    ("shared", ["fasa.modes", "fasa.stats", "fasa.results_io", "fasa.schedule_file", "fasa.progress"]),
    ("pipeline", ["fasa.runtime", "fasa.policy_protocol", "fasa.request", "fasa.feedback_shapes", "fasa.probe",
                  "fasa.sampling", "fasa.executor"]),
    ("policies", ["fasa.policies", "fasa.data", "fasa.envs", "fasa.episodes"]),
    ("edge", ["fasa.serve", "fasa.adapters", "fasa.eval", "fasa.tuning", "fasa.reporting", "fasa.bench"]),
    ("commands", ["fasa.cli", "fasa.train", "fasa.ship", "fasa.__main__"]),
]  # fmt: skip
FACADE = "fasa"
"""The package's __init__: the public names, re-exported from below; it is neither checked nor a target."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {module_name(path): path for path in sorted((SRC / "fasa").rglob("*.py"))}


def layer(module: str) -> int | None:
    for index, (_, prefixes) in enumerate(LAYERS):
        if any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes):
            return index
    return None


def imported_modules(module: str) -> dict[str, int]:
    """The fasa modules MODULE imports (anywhere in its file), each with the line of its first import."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            # `from package import name` imports the submodule where one is named, else the package's own name
            named = [f"{base}.{alias.name}" for alias in node.names]
            names = [name for name in named if name in MODULES]
            if len(names) < len(named):
                names.append(base)
        else:
            continue
        for name in names:
            while name and name not in MODULES:  # `import fasa.x.y` where y is a name: the module that holds it
                name = name.rpartition(".")[0]
            if name.startswith(FACADE) and name not in (module, FACADE):
                found.setdefault(name, node.lineno)
    return found


IMPORTS = {module: imported_modules(module) for module in MODULES if module != FACADE}


def test_the_modules_are_found():
    assert "fasa.controller" in IMPORTS and "fasa.cli" in IMPORTS, f"no fasa modules under {SRC}"


def test_every_module_has_a_layer():
    unlayered = sorted(module for module in IMPORTS if layer(module) is None)
    assert not unlayered, f"modules in no layer of docs/architecture.md (add them to LAYERS): {', '.join(unlayered)}"


def test_no_module_imports_from_a_layer_above_its_own():
    upward = [
        f"{module}:{line} ({LAYERS[layer(module)][0]}) imports {target} ({LAYERS[layer(target)][0]})"
        for module, targets in IMPORTS.items()
        for target, line in sorted(targets.items())
        if layer(module) is not None and layer(target) is not None and layer(target) > layer(module)
    ]
    assert not upward, "imports that point up a layer (docs/architecture.md):\n" + "\n".join(upward)


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None (a depth-first search without recursion)."""
    state: dict[str, str] = {}  # "open" while on the search path, "done" after
    for root in sorted(graph):
        if root in state:
            continue
        path, iterators = [root], [iter(sorted(graph[root]))]
        state[root] = "open"
        while path:
            target = next(iterators[-1], None)
            if target is None:
                state[path.pop()] = "done"
                iterators.pop()
            elif state.get(target) == "open":
                return path[path.index(target) :] + [target]
            elif target not in state:
                state[target] = "open"
                path.append(target)
                iterators.append(iter(sorted(graph.get(target, {}))))
    return None


def test_the_imports_among_modules_hold_no_cycle():
    cycle = find_cycle(IMPORTS)
    assert cycle is None, "an import cycle: " + "; ".join(
        f"{module}:{IMPORTS[module][target]} imports {target}" for module, target in pairwise(cycle)
    )


def test_the_cycle_search_finds_a_cycle_and_names_it():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}, "c": {"a": 2, "b": 3}}) is None
