"""The package's imports run one way: a module never imports one above it (issue 15).

From the bottom up:

    errors, config, geometry                        the vocabulary
    io                                              files in and out
    frontend, backend                               the method (stems -> observations; association, graph)
    pipeline, reproject, outputs, validation, summary  one correction, its products and checks
    report, cli, batch, forestslam/__init__.py      the top: reports, the command line, campaigns, the public API
    simulate                                        beside the top: it uses the bottom and io; nothing
                                                    below the top uses it

Beside "nothing imports upward": the core (all but the top and simulate) never imports report, cli, batch,
simulate or the package root; io never imports frontend, backend or pipeline; the front-end never imports
the back-end, and the back-end takes from the front-end only its data types (``BACKEND_MAY_TAKE``).

Every ``import`` in every module under forestslam/ counts: at module level, inside functions, under
``if TYPE_CHECKING``; relative imports are resolved against the importing module's package. The one
exception: ``from forestslam import __version__`` (set before the root's own imports) is allowed anywhere.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "forestslam"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE
ROOT = "<root>"  # the part of forestslam/__init__.py: the public API, which imports pipeline and report

BOTTOM, IO, METHOD, PRODUCTS, TOP = range(5)
LAYER_NAMES = ("bottom", "io", "method", "products", "top")
LAYER = {
    "errors": BOTTOM,
    "config": BOTTOM,
    "geometry": BOTTOM,
    "io": IO,
    "frontend": METHOD,
    "backend": METHOD,
    "pipeline": PRODUCTS,
    "reproject": PRODUCTS,
    "outputs": PRODUCTS,
    "validation": PRODUCTS,
    "summary": PRODUCTS,
    "report": TOP,
    "api": TOP,
    "cli": TOP,
    "batch": TOP,
    ROOT: TOP,
}
SIMULATE = "simulate"
CORE = {part for part, layer in LAYER.items() if layer < TOP}
NEVER_IN_CORE = {"report", "api", "cli", "batch", SIMULATE, ROOT}
# A real cloud surveyed again (simulate/real/) finds its ground and stems with the front-end.
SIMULATE_MAY_IMPORT = {"errors", "config", "geometry", "io", "frontend", SIMULATE}
# The front-end's data types the back-end may import (found so on issue 15's layout): classes only.
BACKEND_MAY_TAKE = {"StemFits", "Observations"}


@dataclass(frozen=True)
class Import:
    """One import of a forestslam module by a forestslam module."""

    path: Path  # the importing file
    line: int
    statement: str  # as written
    importer: str  # dotted module name of the importing file
    target: str  # dotted module name imported (``from m import x``: m.x when that is a module, else m)
    names: tuple[str, ...]  # the names taken (``from m import a, b``), () for ``import m``
    where: str  # "module level", "in f()", "under TYPE_CHECKING"

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.statement}  [{self.where}; -> {self.target}]"


def package_modules(package_dir: Path, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under ``package_dir``."""
    out = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = [package, *path.relative_to(package_dir).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def part_of(module: str) -> str:
    """The layout's part of a dotted module name: 'io' for forestslam.io.las, ROOT for forestslam."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ROOT


class _Collector(ast.NodeVisitor):
    def __init__(self, path: Path, module: str, modules: dict[str, Path], package: str, shown: Path):
        self.path, self.module, self.modules, self.package, self.shown = path, module, modules, package, shown
        is_package = path.name == "__init__.py"
        self.base = module.split(".") if is_package else module.split(".")[:-1]
        self.where: list[str] = []
        self.found: list[Import] = []

    def _context(self) -> str:
        return self.where[-1] if self.where else "module level"

    def _scope(self, node, label: str) -> None:
        self.where.append(label)
        self.generic_visit(node)
        self.where.pop()

    def visit_FunctionDef(self, node):
        self._scope(node, f"in {node.name}()")

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_If(self, node):
        test = node.test
        if (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
            isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
        ):
            self.where.append("under TYPE_CHECKING")
            for child in node.body:
                self.visit(child)
            self.where.pop()
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def _add(self, node, target: str, names: tuple[str, ...]) -> None:
        self.found.append(
            Import(self.shown, node.lineno, ast.unparse(node), self.module, target, names, self._context())
        )

    def visit_Import(self, node):
        for alias in node.names:
            if alias.name == self.package or alias.name.startswith(self.package + "."):
                self._add(node, alias.name, ())

    def visit_ImportFrom(self, node):
        if node.level:
            if node.level > len(self.base):
                raise ValueError(f"{self.shown}:{node.lineno}: relative import beyond the package: {ast.unparse(node)}")
            base = self.base[: len(self.base) - node.level + 1]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if not (source == self.package or source.startswith(self.package + ".")):
            return
        # ``from m import x`` imports module m.x when there is one, else takes the name x from m.
        by_target: dict[str, list[str]] = {}
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            by_target.setdefault(sub if sub in self.modules else source, []).append(alias.name)
        for target, names in by_target.items():
            self._add(node, target, tuple(names))


def collect_imports(package_dir: Path = PACKAGE_DIR, package: str = PACKAGE) -> list[Import]:
    """Every import of the package by its own modules, at any depth of any module."""
    modules = package_modules(package_dir, package)
    found = []
    for module, path in modules.items():
        shown = path.relative_to(package_dir.parent)
        collector = _Collector(path, module, modules, package, shown)
        collector.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        found.extend(collector.found)
    return found


def _only_version(imp: Import) -> bool:
    return part_of(imp.target) == ROOT and imp.names == ("__version__",)


def _layer_text(part: str) -> str:
    return f"{part} ({LAYER_NAMES[LAYER[part]]})" if part in LAYER else part


# Each rule: (id, what it says, broken(import, importer's part, target's part) -> bool).
RULES = [
    (
        "placed",
        "every module has a place in the layout (add a new part to LAYER in tests/test_layout.py)",
        lambda imp, src, dst: src not in LAYER and src != SIMULATE or dst not in LAYER and dst != SIMULATE,
    ),
    (
        "downward",
        "imports run downward: a module never imports one of a higher layer",
        lambda imp, src, dst: src in LAYER and dst in LAYER and LAYER[dst] > LAYER[src] and not _only_version(imp),
    ),
    (
        "core-not-top",
        "the core never imports report, cli, batch, simulate or the package root",
        lambda imp, src, dst: src in CORE and dst in NEVER_IN_CORE and not _only_version(imp),
    ),
    (
        "io-below-method",
        "io never imports frontend, backend or pipeline",
        lambda imp, src, dst: src == "io" and dst in {"frontend", "backend", "pipeline"},
    ),
    (
        "frontend-not-backend",
        "the front-end never imports the back-end",
        lambda imp, src, dst: src == "frontend" and dst == "backend",
    ),
    (
        "backend-takes-types",
        f"the back-end imports from the front-end only its data types ({', '.join(sorted(BACKEND_MAY_TAKE))})",
        lambda imp, src, dst: (
            src == "backend" and dst == "frontend" and (not imp.names or not set(imp.names) <= BACKEND_MAY_TAKE)
        ),
    ),
    (
        "simulate-beside",
        "simulate imports only errors, config, geometry and io",
        lambda imp, src, dst: src == SIMULATE and dst not in SIMULATE_MAY_IMPORT and not _only_version(imp),
    ),
]
RULE_TEXT = {rule_id: text for rule_id, text, _ in RULES}


def offences(imports: list[Import]) -> dict[str, list[Import]]:
    """Rule id -> the imports that break it."""
    out: dict[str, list[Import]] = {rule_id: [] for rule_id, _, _ in RULES}
    for imp in imports:
        src, dst = part_of(imp.importer), part_of(imp.target)
        if src == dst:
            continue  # within one part (forestslam.io.las -> forestslam.io.atomic)
        for rule_id, _, broken in RULES:
            if broken(imp, src, dst):
                out[rule_id].append(imp)
    return out


def describe(rule_id: str, found: list[Import]) -> str:
    lines = [f"{len(found)} import(s) break the rule: {RULE_TEXT[rule_id]}"]
    lines += [f"  {imp}  ({_layer_text(part_of(imp.importer))} -> {_layer_text(part_of(imp.target))})" for imp in found]
    return "\n".join(lines)


@pytest.fixture(scope="module")
def real_imports() -> list[Import]:
    return collect_imports()


@pytest.mark.parametrize("rule_id", [rule_id for rule_id, _, _ in RULES])
def test_imports_keep_the_layout(real_imports, rule_id):
    found = offences(real_imports)[rule_id]
    if found:
        pytest.fail(describe(rule_id, found), pytrace=False)


def test_the_checker_reads_the_real_package(real_imports):
    # Not vacuous: it sees the known imports, relative, absolute, function-local and TYPE_CHECKING.
    assert len(real_imports) > 100
    seen = {(imp.importer, imp.target) for imp in real_imports}
    assert ("forestslam.pipeline", "forestslam.backend.rounds") in seen  # from .backend.rounds import
    assert ("forestslam.report.api", "forestslam.report.figures") in seen  # from . import figures as fig
    assert ("forestslam", "forestslam.report") in seen  # the root's public API
    assert any(imp.where == "under TYPE_CHECKING" and imp.importer == "forestslam.pipeline" for imp in real_imports)
    assert any(imp.where.startswith("in ") for imp in real_imports)


def test_every_module_has_a_place():
    unplaced = sorted(
        str(path)
        for module, path in package_modules(PACKAGE_DIR).items()
        if part_of(module) not in LAYER and part_of(module) != SIMULATE
    )
    assert not unplaced, f"not placed in the layout (add their part to LAYER in tests/test_layout.py): {unplaced}"


def test_backend_may_take_only_classes_of_the_frontend():
    classes = {
        node.name
        for path in (PACKAGE_DIR / "frontend").rglob("*.py")
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
        if isinstance(node, ast.ClassDef)
    }
    assert BACKEND_MAY_TAKE <= classes


# --- the checker on a synthetic package ----------------------------------------------------------------
SYNTHETIC = {
    "__init__.py": "__version__ = '0'\nfrom .report import accuracy\n",
    "errors.py": "",
    "geometry/__init__.py": "",
    "geometry/pose.py": "from .. import __version__\nfrom ..errors import *\n",
    "io/__init__.py": "",
    "io/las.py": (
        "from typing import TYPE_CHECKING\n"
        "import numpy\n"
        "from ..geometry.pose import *\n"
        "if TYPE_CHECKING:\n"
        "    from ..frontend.stems import StemFits\n"  # line 5: io -> frontend
        "def read():\n"
        "    from forestslam.pipeline import correct\n"  # line 7: io -> pipeline, absolute
        "    return correct\n"
    ),
    "frontend/__init__.py": "from . import stems\n",
    "frontend/stems.py": (
        "class StemFits:\n    def f(self):\n        import forestslam.backend.graph\n"
    ),  # line 3: frontend -> backend
    "frontend/observations.py": "class Observations:\n    pass\ndef observe():\n    pass\n",
    "backend/__init__.py": "",
    "backend/graph.py": (
        "from ..frontend.stems import StemFits\n"  # a data type: fine
        "from ..frontend.observations import Observations, observe\n"  # line 2: a function
        "from ..frontend import stems\n"
    ),  # line 3: a module
    "pipeline.py": "from .backend.graph import *\n",
    "outputs.py": "def write():\n    from .report.folder import write_report_data\n",  # line 2: core -> report
    "report/__init__.py": "from ..pipeline import *\nfrom .. import __version__\n",
    "report/folder.py": "",
    "cli.py": "from .simulate import survey\nfrom . import report, batch\n",
    "batch.py": "",
    "simulate/__init__.py": "",
    "simulate/survey.py": "from ..io.las import *\n\ndef real():\n    from ..backend.graph import optimize\n",
    "summary.py": "import forestslam.simulate.survey as s\nimport forestslam\n",  # core -> simulate, root
}


@pytest.fixture
def synthetic(tmp_path) -> Path:
    root = tmp_path / PACKAGE
    for name, text in SYNTHETIC.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_checker_catches_synthetic_offences(synthetic):
    imports = collect_imports(synthetic)
    found = {rule_id: sorted((str(imp.path), imp.line) for imp in imps) for rule_id, imps in offences(imports).items()}
    p = lambda name: str(Path(PACKAGE) / name)  # noqa: E731
    assert found == {
        "placed": [],
        "downward": [(p("io/las.py"), 5), (p("io/las.py"), 7), (p("outputs.py"), 2), (p("summary.py"), 2)],
        "core-not-top": [(p("outputs.py"), 2), (p("summary.py"), 1), (p("summary.py"), 2)],
        "io-below-method": [(p("io/las.py"), 5), (p("io/las.py"), 7)],
        "frontend-not-backend": [(p("frontend/stems.py"), 3)],
        "backend-takes-types": [(p("backend/graph.py"), 2), (p("backend/graph.py"), 3)],
        "simulate-beside": [(p("simulate/survey.py"), 4)],
    }
    by_line = {(str(imp.path), imp.line): imp for imp in imports}
    assert by_line[p("io/las.py"), 5].where == "under TYPE_CHECKING"
    assert by_line[p("io/las.py"), 7].where == "in read()"
    assert by_line[p("io/las.py"), 7].target == "forestslam.pipeline"
    assert by_line[p("report/__init__.py"), 2].target == PACKAGE  # from .. import __version__
    assert by_line[p("frontend/__init__.py"), 1].target == "forestslam.frontend.stems"
    text = describe("io-below-method", offences(imports)["io-below-method"])
    assert f"{p('io/las.py')}:7: from forestslam.pipeline import correct" in text
    assert "io never imports frontend, backend or pipeline" in text and "io (io) -> pipeline (products)" in text


def test_checker_places_a_new_part_or_fails(synthetic):
    (synthetic / "plugins.py").write_text("from .errors import *\n")
    assert [str(imp.path) for imp in offences(collect_imports(synthetic))["placed"]] == [
        str(Path(PACKAGE) / "plugins.py")
    ]


def test_checker_refuses_a_relative_import_beyond_the_package(synthetic):
    (synthetic / "errors.py").write_text("from .. import elsewhere\n")
    with pytest.raises(ValueError, match="beyond the package"):
        collect_imports(synthetic)
