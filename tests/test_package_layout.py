"""The installed package holds library code: frozen references and oracles live with the tests, and
no module is named like a third-party package (which would need sys.path surgery to import it)."""

import pkgutil
import re
from pathlib import Path

import nftorch

PACKAGE = Path(nftorch.__file__).resolve().parent
SOURCES = sorted(PACKAGE.rglob("*.py"))


def modules() -> list[str]:
    return [m.name for m in pkgutil.walk_packages([str(PACKAGE)], "nftorch.")]


def test_no_frozen_references_in_the_package():
    assert "nftorch.bench" in modules()  # the walk sees the package
    assert not [m for m in modules() if m.rsplit(".", 1)[-1] == "reference"]
    importing = [p.name for p in SOURCES
                 if re.search(r"from \.+reference import|nftorch\.reference", p.read_text(encoding="utf-8"))]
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
