"""The package's import graph: no cycle, and no stage importing a later one.

Walks every module's imports with ``ast`` (top-level ones and those inside functions, which
hide a cycle without removing it); the only ones left out are those inside a module-level
``__getattr__`` (the lazy re-exports that keep an old import path working) and inside
``if __name__ == "__main__":`` (a script's entry, which nothing imports).
"""

import ast
from pathlib import Path

import cavityplan

PKG = Path(cavityplan.__file__).parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    mods = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}
    mods["cavityplan._core"] = (
        PKG / "_core.pyi"
    )  # the compiled core: imports nothing of the package
    return mods


def _lazy_reexport_nodes(tree: ast.Module) -> set[int]:
    skip = set()
    for node in tree.body:
        lazy = isinstance(node, ast.FunctionDef) and node.name == "__getattr__"
        main = isinstance(node, ast.If) and "__main__" in ast.unparse(node.test) and "__name__" in ast.unparse(node.test)
        if lazy or main:
            skip.update(id(n) for n in ast.walk(node))
    return skip


def _resolve(name: str, modules) -> str | None:
    """The package module ``name`` names, or its closest package-module parent."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(modules=None) -> dict[str, set[str]]:
    """``graph[a]`` = the package modules ``a`` imports (an ``from . import x`` of a submodule counts as x)."""
    modules = modules or _modules()
    graph = {}
    for name, path in modules.items():
        if path.suffix != ".py":
            graph[name] = set()
            continue
        tree = ast.parse(path.read_text(), str(path))
        skip = _lazy_reexport_nodes(tree)
        is_pkg = path.name == "__init__.py"
        base = name if is_pkg else name.rpartition(".")[0]
        out = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.split(".")[0] == "cavityplan"]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = base.split(".")
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    mod = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                    if mod.split(".")[0] != "cavityplan":
                        continue
                # "from pkg import sub" imports the submodule sub; "from mod import name" the module
                targets = [
                    f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names
                ]
            else:
                continue
            for t in targets:
                r = _resolve(t, modules)
                if r is not None and r != name:
                    out.add(r)
        graph[name] = out
    return graph


def find_cycle(graph) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None. Package ``__init__``
    modules are left out as targets: importing a submodule always runs its parents' ``__init__``,
    which is not a dependency of the submodule's code."""
    packages = {n for n, p in _modules().items() if p.name == "__init__.py"}
    edges = {
        a: {b for b in bs if b not in packages} for a, bs in graph.items() if a not in packages
    }
    state, stack = {}, []

    def visit(a):
        state[a] = 1
        stack.append(a)
        for b in sorted(edges.get(a, ())):
            if state.get(b) == 1:
                return stack[stack.index(b) :] + [b]
            if b not in state:
                found = visit(b)
                if found:
                    return found
        stack.pop()
        state[a] = 2
        return None

    for a in sorted(edges):
        if a not in state:
            found = visit(a)
            if found:
                return found
    return None


def test_the_package_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_check_sees_a_cycle():
    # The check itself can fail: the fitting <-> model cycle that the package once had is found.
    g = import_graph()
    g["cavityplan.fitting"] = g["cavityplan.fitting"] | {"cavityplan.model"}
    cycle = find_cycle(g)
    assert cycle is not None and {"cavityplan.fitting", "cavityplan.model"} <= set(cycle)


_CORE = ("cavityplan.model", "cavityplan.fitting", "cavityplan.kinematics", "cavityplan.volume", "cavityplan.geometry",
         "cavityplan.heightmap", "cavityplan._validate", "cavityplan._files", "cavityplan._options")  # fmt: skip
_LATER = ("cavityplan.simulate", "cavityplan.experiments", "cavityplan.cli", "cavityplan.resection_cli")
#: module prefix -> prefixes it must not import. The pipeline runs oct (scans -> surfaces) ->
#: dataset (surfaces -> tuples) -> the depth model and its core (fit, predict, plan); the
#: simulator and the experiments sit on top, the CLI above all. A stage imports only earlier
#: ones and the core; the core imports no stage.
RULES = {
    "cavityplan.oct": ("cavityplan.dataset", "cavityplan.planning", "cavityplan.resection") + _LATER,
    "cavityplan.dataset": ("cavityplan.planning", "cavityplan.resection") + _LATER,
    **{m: ("cavityplan.oct", "cavityplan.dataset", "cavityplan.planning", "cavityplan.resection") + _LATER for m in _CORE},
    "cavityplan.simulate": ("cavityplan.dataset", "cavityplan.experiments", "cavityplan.cli", "cavityplan.resection_cli"),
    "cavityplan.planning": ("cavityplan.oct", "cavityplan.dataset") + _LATER,
    "cavityplan.resection": ("cavityplan.dataset",) + _LATER,
}


def _under(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def layering_violations(graph) -> list[tuple[str, str]]:
    bad = []
    for a, bs in graph.items():
        for prefix, banned in RULES.items():
            if _under(a, prefix):
                bad += [(a, b) for b in bs if any(_under(b, x) for x in banned)]
    return sorted(set(bad))


def test_no_stage_imports_a_later_stage():
    bad = layering_violations(import_graph())
    assert not bad, f"modules importing a later stage: {bad}"


def test_the_layering_check_sees_an_upward_import():
    # oct/cavity.py once imported cavityplan.dataset for one constant.
    g = import_graph()
    g["cavityplan.oct.cavity"] = g["cavityplan.oct.cavity"] | {"cavityplan.dataset"}
    assert ("cavityplan.oct.cavity", "cavityplan.dataset") in layering_violations(g)


def test_the_old_import_paths_still_work():
    import cavityplan.dataset
    import cavityplan.experiments.oct_real
    import cavityplan.experiments.oct_robustness
    import cavityplan.geometry
    import cavityplan.simulate.synthetic
    from cavityplan.dataset import CURVATURE_SIGNIFICANCE
    from cavityplan.experiments.table1 import CavityRecord, process_dataset
    from cavityplan.fitting import fit_depth_model
    from cavityplan.oct import QuadraticSurface

    assert fit_depth_model is cavityplan.fit_depth_model
    assert (
        process_dataset is cavityplan.dataset.process_dataset
        and CavityRecord is cavityplan.dataset.CavityRecord
    )
    assert (
        QuadraticSurface is cavityplan.oct.QuadricSurface
        and CURVATURE_SIGNIFICANCE == cavityplan.geometry.CURVATURE_SIGNIFICANCE
    )
