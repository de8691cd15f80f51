"""The import graph of ``mvg/`` against the layer table of ``docs/architecture.md``.

The graph is read from the source with :mod:`ast`: every ``import`` of the package, at module level,
inside functions, and under ``if TYPE_CHECKING:``. The table at the top of the architecture page
gives each module its floor; the test fails

- when the table and the package do not list the same modules (one row per module);
- on any import from a module to one on a higher floor;
- on any cycle of imports;
- on a function-level import that defers no heavy or optional dependency (:data:`HEAVY`), or whose
  ``# lazy: ...`` comment (on the line above, or at the end of its line) does not name one that it
  defers;
- when a module other than ``mvg.hints`` (and the CLI's version line) imports ``mvg._core``.

The last tests plant a reverse import and a cycle in a package built in a temporary folder, so the
checks are seen to fail.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
#: Dependencies worth importing inside a function: seconds to import, or optional (an extra).
HEAVY = frozenset({"torch", "scipy", "cv2", "trimesh", "pycolmap", "tensorboard"})
#: Third-party modules that stand for another dependency (an optional one shipped inside torch's tree).
ALIASES = {"torch.utils.tensorboard": "tensorboard"}
#: The only importers of the compiled core: the hints module, and the CLI for its version line.
CORE_IMPORTERS = frozenset({"mvg.hints", "mvg.cli"})


@dataclass(frozen=True)
class Import:
    """One imported name: ``source`` imports ``target`` (a module of the package, or the top-level
    name of a dependency) at ``line``."""

    source: str
    target: str
    line: int
    lazy: bool  # inside a function
    typing_only: bool  # under ``if TYPE_CHECKING:``
    comment: str  # the ``# lazy: ...`` comment of a function-level import ("" when none)


def package_modules(package: Path) -> dict[str, Path]:
    """``{dotted name: file}`` of every module of ``package`` (a compiled one by its ``.pyi`` stub)."""
    modules = {}
    for path in sorted(package.rglob("*.py")) + sorted(package.rglob("*.pyi")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules.setdefault(".".join(parts), path)
    return modules


def _lazy_comments(source: str) -> dict[int, str]:
    """``{line: text}`` of the ``# lazy: ...`` comments of a file."""
    found = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT and re.match(r"#\s*lazy:", token.string):
            found[token.start[0]] = token.string
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve(name: str, modules: Mapping[str, Path], root: str) -> str:
    """The module ``name`` stands for: the longest module of the package it names, or a dependency."""
    if name == root or name.startswith(root + "."):
        while name not in modules and "." in name:
            name = name.rpartition(".")[0]
        return name
    for prefix, alias in ALIASES.items():
        if name == prefix or name.startswith(prefix + "."):
            return alias
    return name.partition(".")[0]


def module_imports(name: str, path: Path, modules: Mapping[str, Path], root: str) -> list[Import]:
    """Every import of the module ``name`` (file ``path``)."""
    source = path.read_text()
    comments = _lazy_comments(source)
    lines = source.splitlines()
    found: list[Import] = []
    package = name if path.stem == "__init__" else name.rpartition(".")[0]

    def comment_of(node: ast.stmt, body: list[ast.stmt]) -> str:
        # its own, or the one above the first import of its run (imports on consecutive lines)
        start = body.index(node)
        while (
            start > 0
            and isinstance(body[start - 1], (ast.Import, ast.ImportFrom))
            and body[start - 1].end_lineno == body[start].lineno - 1
        ):
            start -= 1
        above = body[start].lineno - 1
        while above >= 1 and lines[above - 1].strip().startswith("#") and above not in comments:
            above -= 1
        return comments.get(node.lineno) or comments.get(above, "")

    def visit(body: list[ast.stmt], lazy: bool, typing_only: bool) -> None:
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                if isinstance(node, ast.Import):
                    targets = [alias.name for alias in node.names]
                else:
                    base = node.module or ""
                    if node.level:
                        up = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                        base = f"{up}.{base}" if base else up
                    targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
                comment = comment_of(node, body) if lazy else ""
                for target in targets:
                    if target != "__future__":
                        found.append(Import(name, _resolve(target, modules, root), node.lineno, lazy, typing_only, comment))
                continue
            inner = lazy or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(node, ast.If) and _is_type_checking(node.test):
                visit(node.body, lazy, True)
                visit(node.orelse, lazy, typing_only)
                continue
            for field in ("body", "orelse", "finalbody"):  # every statement list of a statement
                visit(getattr(node, field, []), inner, typing_only)
            for block in (*getattr(node, "handlers", ()), *getattr(node, "cases", ())):  # try, match
                visit(block.body, inner, typing_only)

    visit(ast.parse(source, filename=str(path)).body, False, False)
    return found


def import_graph(package: Path) -> tuple[dict[str, Path], list[Import]]:
    """The modules of ``package`` and all their imports."""
    modules = package_modules(package)
    edges = [imp for name, path in modules.items() for imp in module_imports(name, path, modules, package.name)]
    return modules, edges


def read_floors(doc: Path, root: str = "mvg") -> dict[str, int]:
    """``{module: floor}`` of the rows ``| floor | `module` | purpose |`` of the doc's layer table,
    which must list the floors bottom to top."""
    floors: dict[str, int] = {}
    last = -1
    for line in doc.read_text().splitlines():
        match = re.match(r"\|\s*(\d+)\s*\|\s*`([\w.]+)`\s*\|\s*(.*?)\s*\|\s*$", line)
        if not match or not (match[2] == root or match[2].startswith(root + ".")):
            continue
        floor, module, purpose = int(match[1]), match[2], match[3]
        if module in floors:
            raise AssertionError(f"{doc.name}: {module} is listed twice")
        if floor < last:
            raise AssertionError(f"{doc.name}: the layer table goes bottom to top, but {module} (floor {floor}) follows floor {last}")
        if not purpose:
            raise AssertionError(f"{doc.name}: {module} has no purpose")
        floors[module] = last = floor
    return floors


def read_picture(doc: Path, floors: Mapping[str, int], root: str = "mvg") -> dict[str, int]:
    """``{module: floor}`` of the doc's layer picture (the first ``text`` block: ``N  a, b.*`` per
    floor, top floor first; names without the ``mvg.`` prefix, ``x.*`` a package and its modules)."""
    block = re.search(r"```text\n(.*?)```", doc.read_text(), re.S)
    if block is None:
        raise AssertionError(f"{doc.name}: no layer picture (a ```text block)")
    picture: dict[str, int] = {}
    last = None
    for line in block[1].splitlines():
        floor_text, _, names = line.strip().partition("  ")
        floor = int(floor_text)
        if last is not None and floor >= last:
            raise AssertionError(f"{doc.name}: the layer picture goes top to bottom, but floor {floor} follows {last}")
        last = floor
        for name in (n.strip() for n in names.split(",")):
            full = root if name == root else f"{root}.{name.removesuffix('.*')}"
            members = [m for m in floors if m == full or m.startswith(full + ".")] if name.endswith(".*") else [full]
            picture.update(dict.fromkeys(members, floor))
    return picture


def upward_imports(edges: Iterable[Import], floors: Mapping[str, int]) -> list[str]:
    """The imports of a module of a higher floor by one of a lower floor."""
    return [
        f"{e.source} (floor {floors[e.source]}) imports {e.target} (floor {floors[e.target]}), line {e.line}"
        for e in edges
        if e.target in floors and e.source in floors and floors[e.target] > floors[e.source]
    ]


def cycles(edges: Iterable[Import], modules: Iterable[str]) -> list[list[str]]:
    """The import cycles: each strongly connected group of modules (or a module importing itself)."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for e in edges:
        if e.target in graph:
            graph[e.source].add(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def connect(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                connect(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                group.append(top)
                if top == node:
                    break
            if len(group) > 1 or node in graph[node]:
                groups.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return groups


def loaded_at_import(modules: Mapping[str, Path], edges: Iterable[Import], root: str) -> dict[str, set[str]]:
    """``{module: dependencies}``: what importing the module loads (module-level imports, followed
    through the package's modules and the ``__init__`` of every package on the way)."""
    direct: dict[str, set[str]] = {m: set() for m in modules}
    for e in edges:
        if not e.lazy and not e.typing_only:
            direct[e.source].add(e.target)
    for m in modules:  # importing a.b.c runs a and a.b first
        parts = m.split(".")
        direct[m].update(".".join(parts[:i]) for i in range(1, len(parts)))
    memo: dict[str, set[str]] = {}

    def closure(m: str, seen: frozenset[str]) -> set[str]:
        if m in memo:
            return memo[m]
        out: set[str] = set()
        for t in direct[m]:
            if t in modules:
                if t not in seen:
                    out |= closure(t, seen | {t})
            elif t != root:
                out.add(t)
        memo[m] = out
        return out

    return {m: closure(m, frozenset({m})) for m in modules}


def unjustified_lazy_imports(modules: Mapping[str, Path], edges: list[Import], root: str) -> list[str]:
    """The function-level imports that defer no :data:`HEAVY` dependency the importing module does not
    already load, or whose ``# lazy:`` comment names none of those they defer."""
    loads = loaded_at_import(modules, edges, root)
    problems = []
    for e in edges:
        if not e.lazy or e.typing_only:
            continue
        brings = ({e.target} | loads[e.target]) if e.target in modules else {e.target}
        deferred = (brings - loads[e.source]) & HEAVY
        where = f"{e.source}, line {e.line}: import of {e.target}"
        if not deferred:
            problems.append(f"{where} defers no heavy or optional dependency: import it at module level")
        elif not any(re.search(rf"\b{name}\b", e.comment) for name in deferred):
            problems.append(f"{where} needs a comment '# lazy: ...' naming what it defers ({', '.join(sorted(deferred))})")
    return problems


# ----------------------------------------------------------------------------- the package


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, Path], list[Import]]:
    return import_graph(ROOT / "mvg")


@pytest.fixture(scope="module")
def floors() -> dict[str, int]:
    return read_floors(DOC)


def test_the_layer_table_lists_every_module_once(graph, floors) -> None:
    modules, _ = graph
    assert sorted(set(modules) - set(floors)) == [], "modules missing from the layer table of docs/architecture.md"
    assert sorted(set(floors) - set(modules)) == [], "rows of the layer table that name no module"
    assert floors["mvg"] == 0 and min(floors.values()) == 0


def test_the_layer_picture_shows_the_table(floors) -> None:
    assert read_picture(DOC, floors) == floors


def test_no_module_imports_from_a_higher_floor(graph, floors) -> None:
    _, edges = graph
    assert upward_imports(edges, floors) == []


def test_the_imports_form_no_cycle(graph) -> None:
    modules, edges = graph
    assert cycles(edges, modules) == []


def test_every_function_level_import_keeps_a_heavy_dependency_lazy(graph) -> None:
    modules, edges = graph
    assert unjustified_lazy_imports(modules, edges, "mvg") == []


def test_only_the_hints_module_imports_the_core(graph) -> None:
    _, edges = graph
    assert {e.source for e in edges if e.target == "mvg._core"} <= CORE_IMPORTERS
    assert any(e.source == "mvg.hints" and e.target == "mvg._core" and not e.lazy for e in edges)


# ----------------------------------------------------------------------------- the checks can fail


def _package(tmp_path: Path, files: Mapping[str, str]) -> Path:
    package = tmp_path / "pkg"
    for name, text in files.items():
        path = package / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return package


def _doc(tmp_path: Path, rows: Mapping[str, int]) -> Path:
    doc = tmp_path / "layers.md"
    doc.write_text("| floor | module | purpose |\n|---|---|---|\n" + "".join(f"| {f} | `{m}` | x |\n" for m, f in rows.items()))
    return doc


def test_a_planted_reverse_import_and_cycle_are_found(tmp_path) -> None:
    package = _package(
        tmp_path,
        {
            "__init__.py": "",
            "low.py": "def f():\n    from pkg.high import g  # lazy: torch\n",  # a lower floor reaching up
            "high.py": "import pkg.low\n\ndef g():\n    pass\n",
            "sub/__init__.py": "from pkg.sub import a\n",
            "sub/a.py": "from pkg.sub.b import x\n",
            "sub/b.py": "from pkg.sub import a\nx = 1\n",  # a cycle a <-> b
        },
    )
    modules, edges = import_graph(package)
    floors = read_floors(_doc(tmp_path, {"pkg": 0, "pkg.low": 0, "pkg.sub": 1, "pkg.sub.a": 1, "pkg.sub.b": 1, "pkg.high": 2}), "pkg")
    assert upward_imports(edges, floors) == ["pkg.low (floor 0) imports pkg.high (floor 2), line 2"]
    assert cycles(edges, modules) == [["pkg.high", "pkg.low"], ["pkg.sub.a", "pkg.sub.b"]]


def test_a_function_level_import_must_defer_something_heavy_and_say_what(tmp_path) -> None:
    package = _package(
        tmp_path,
        {
            "__init__.py": "",
            "light.py": "import json\n",
            "heavy.py": "import torch\n",
            "user.py": (
                "import numpy\n\n"
                "def a():\n    from pkg.light import json  # lazy: torch\n\n"  # defers nothing heavy
                "def b():\n    from pkg.heavy import torch\n\n"  # defers torch, says nothing
                "def c():\n    # lazy: torch (the parser is built without it)\n    import pkg.heavy\n    import pkg.light\n\n"
                "def d():\n    import scipy.spatial  # lazy: scipy\n"
            ),
        },
    )
    modules, edges = import_graph(package)
    assert unjustified_lazy_imports(modules, edges, "pkg") == [
        "pkg.user, line 4: import of pkg.light defers no heavy or optional dependency: import it at module level",
        "pkg.user, line 7: import of pkg.heavy needs a comment '# lazy: ...' naming what it defers (torch)",
        "pkg.user, line 12: import of pkg.light defers no heavy or optional dependency: import it at module level",
    ]


def test_the_layer_table_is_read_bottom_to_top(tmp_path) -> None:
    assert read_floors(_doc(tmp_path, {"pkg": 0, "pkg.a": 1}), "pkg") == {"pkg": 0, "pkg.a": 1}
    with pytest.raises(AssertionError, match="bottom to top"):
        read_floors(_doc(tmp_path, {"pkg.a": 1, "pkg": 0}), "pkg")


if __name__ == "__main__":  # a report of the package as it stands
    mods, imps = import_graph(ROOT / "mvg")
    for problem in unjustified_lazy_imports(mods, imps, "mvg"):
        print(problem)
    print("cycles:", cycles(imps, mods))
    if DOC.is_file():
        table = read_floors(DOC)
        if table:
            print("upward:", upward_imports(imps, table))
            print("missing:", sorted(set(mods) - set(table)), "extra:", sorted(set(table) - set(mods)))
