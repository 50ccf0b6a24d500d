"""The installed package holds library code: frozen references and oracles live with the tests, the
benchmark with the experiments, and no module is named like a third-party package (which would need
sys.path surgery to import it)."""

import pkgutil
import re
from pathlib import Path

import nftorch

PACKAGE = Path(nftorch.__file__).resolve().parent
SOURCES = sorted(PACKAGE.rglob("*.py"))


def modules() -> list[str]:
    return [m.name for m in pkgutil.walk_packages([str(PACKAGE)], "nftorch.")]


def test_no_frozen_references_and_no_benchmark_in_the_package():
    assert "nftorch.tables" in modules()  # the walk sees the package
    assert not [m for m in modules() if m.rsplit(".", 1)[-1] in ("reference", "bench")]
    importing = [p.name for p in SOURCES if re.search(r"from \.+(reference|bench) import|nftorch\.(reference|bench)\b"
                                                      r"|^\s*(from|import) (experiments|bench|reference)\b",
                                                      p.read_text(encoding="utf-8"), re.M)]
    assert not importing, importing


def test_no_module_named_like_a_package_it_imports_and_no_sys_path_surgery():
    assert not [m for m in modules() if m.rsplit(".", 1)[-1] in ("bluesky", "torch", "numpy", "matplotlib")]
    surgery = [p.name for p in SOURCES if re.search(r"sys\.path\s*(\[.*\])?\s*(=|\.insert|\.append|\.remove)",
                                                      p.read_text(encoding="utf-8"))]
    assert not surgery, surgery


def test_io_and_plots_do_not_import_each_other():
    import ast

    def imports(name: str, anywhere: bool) -> set[str]:
        tree = ast.parse((PACKAGE / f"{name}.py").read_text(encoding="utf-8"))
        found = set()
        for node in (ast.walk(tree) if anywhere else tree.body):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                found.add(node.module or "")
                found.update(a.name for a in node.names if not node.module)
        return found

    assert "plots" not in imports("io", anywhere=False)  # matplotlib only when a run directory gets plots
    assert "io" not in imports("plots", anywhere=True)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports, at module level or inside functions (relative or
    absolute; an import of a package's ``__init__`` by its own submodules is not counted)."""
    import ast

    mods = {}
    for p in SOURCES:
        parts = p.relative_to(PACKAGE.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for name, p in mods.items():
        pkg = name if p.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                names = [mod] + [f"{mod}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            deps.update(n for n in names if n in mods and n != name
                        and not (mods[n].name == "__init__.py" and name.startswith(n + ".")))
        graph[name] = deps
    return graph


def test_no_import_cycles_not_even_through_imports_inside_functions():
    graph = _import_graph()
    assert "nftorch.proposals" in graph["nftorch.learned_proposal"]  # the walk sees relative imports
    state: dict[str, int] = {}
    cycles = []

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycles.append(path[path.index(w):] + [w])
            elif w not in state:
                visit(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])
    assert not cycles, cycles
