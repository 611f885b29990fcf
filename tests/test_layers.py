"""The package layout's rules, checked on the source: the import graph of torchsss/ and rig/.

Every ``.py`` file is parsed with ``ast`` (imports inside functions count too: a lazy import is
still a dependency; relative imports are resolved) and the test fails on

(a) an import cycle between modules;
(b) an upward import: a module importing a higher stage of the flow (``STAGES``; modules of one
    stage may import each other, any module may import a lower stage);
(c) library code (anything outside ``torchsss/cli``) importing ``torchsss.cli``;
(d) ``rig`` importing torch, directly or through torchsss (it may import only the torch-free
    ``RIG_MAY_IMPORT``), checked on the graph and by importing every rig module in a subprocess;
(e) a module using another module's private name (``from torchsss.x import _y``, or ``m._y``
    on an imported module ``m``), in torchsss/, rig/ and scripts/; private *modules* such as
    ``torchsss._checks`` are the project's internal rooms and may be imported;
and on an import of a torchsss or rig module that does not exist (a stale path).

Every failure names the importing file, its line and the imported module. The checker works on
any source tree, and ``TestChecker`` runs it on small made-up trees so that each rule is seen to
fire.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("torchsss", "rig")

#: The stages of the flow, lowest first: a module may import its own stage and lower ones.
STAGES = {
    "torchsss": 0,              # the package root: lazy access to the subpackages only
    "torchsss._checks": 0,      # argument checks
    "torchsss._cli_errors": 0,  # the CLIs' one-line error report (torch-free; rig uses it)
    "torchsss.io": 0,           # atomic writes (torch-free; rig uses them), EXR
    "torchsss.physics": 1,
    "torchsss.geometry": 2,
    "torchsss.data": 3,
    "torchsss.simulate": 4,
    "torchsss.capture": 4.5,    # calibration, resampling captures: above simulate (virtual rig)
    "torchsss.model": 5,
    "torchsss.fit": 6,
    "torchsss.deploy": 7,
    "torchsss.render": 8,
    "torchsss.interop": 8.5,    # other renderers' files: above render, below demo
    "torchsss.view": 8.7,       # the browser viewer: serves an export, above render
    "torchsss.demo": 9,
    "torchsss.cli": 10,
    "torchsss.__main__": 10,
}
#: Code that may import torchsss.cli: the CLI itself and ``python -m torchsss``.
CLI = ("torchsss.cli", "torchsss.__main__")
#: The torchsss modules rig may import (torch-free; their closure is checked too).
RIG_MAY_IMPORT = ("torchsss.io.files", "torchsss._cli_errors")


@dataclass(frozen=True)
class Import:
    """One import site: ``importer`` (a module) imports ``target`` (a dotted name) at ``line``;
    ``names`` are what a ``from`` import takes from it."""

    importer: str
    file: str
    line: int
    target: str
    names: tuple[str, ...] = ()

    def where(self) -> str:
        return f"{self.file}:{self.line}"


@dataclass
class Graph:
    root: Path
    packages: tuple[str, ...]
    modules: dict[str, Path] = field(default_factory=dict)  # dotted name -> file
    imports: list[Import] = field(default_factory=list)
    private_uses: list[tuple[str, int, str]] = field(default_factory=list)  # file, line, name

    def is_internal(self, name: str) -> bool:
        return name.split(".")[0] in self.packages

    def rel(self, mod: str) -> str:
        return self.modules[mod].relative_to(self.root).as_posix()


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve_from(graph: Graph, importer: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    is_pkg = graph.modules[importer].name == "__init__.py"
    base = importer.split(".") if is_pkg else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _dotted(node: ast.AST) -> list[str] | None:
    """``a.b.c`` as ``["a", "b", "c"]``; None when it does not start at a plain name."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(parts)]


def _scan(graph: Graph, mod: str | None, path: Path, *, imports: bool) -> None:
    """Record the import sites of one file (when ``imports``) and its uses of private names."""
    rel = path.relative_to(graph.root).as_posix()
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
    bound: dict[str, str] = {}  # local name -> internal module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if graph.is_internal(a.name):
                    top = a.name if a.asname else a.name.split(".")[0]
                    bound[a.asname or top] = top
                if imports and mod is not None:
                    graph.imports.append(Import(mod, rel, node.lineno, a.name))
        elif isinstance(node, ast.ImportFrom):
            target = _resolve_from(graph, mod, node) if mod is not None else (node.module or "")
            if not graph.is_internal(target):
                if imports and mod is not None:
                    graph.imports.append(Import(mod, rel, node.lineno, target,
                                                tuple(a.name for a in node.names)))
                continue
            mods, names = [], []
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in graph.modules:  # a submodule: importing it is a module import
                    mods.append(sub)
                    bound[a.asname or a.name] = sub
                else:
                    names.append(a.name)
                    if _is_private(a.name):
                        graph.private_uses.append((rel, node.lineno, f"{target}.{a.name}"))
            if imports and mod is not None:
                for sub in mods:
                    graph.imports.append(Import(mod, rel, node.lineno, sub))
                if names or not mods:
                    graph.imports.append(Import(mod, rel, node.lineno, target, tuple(names)))
        elif (isinstance(node, ast.Call) and imports and mod is not None
              and _dotted(node.func) in (["importlib", "import_module"], ["import_module"])
              and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            graph.imports.append(Import(mod, rel, node.lineno, node.args[0].value))
    # m._y on a module m bound by an import (after the walk: every binding is known)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        parts = _dotted(node)
        if not parts or parts[0] not in bound:
            continue
        modname = bound[parts[0]]
        for attr in parts[1:]:
            if f"{modname}.{attr}" in graph.modules:
                modname = f"{modname}.{attr}"  # still walking down packages
                continue
            if _is_private(attr):
                graph.private_uses.append((rel, node.lineno, f"{modname}.{attr}"))
            break


def build_graph(root: Path, packages=PACKAGES, extra_dirs=("scripts",)) -> Graph:
    """The import graph of ``packages`` under ``root``; files in ``extra_dirs`` are scanned for
    private-name uses only (they are not modules of the packages)."""
    graph = Graph(root=root, packages=tuple(packages))
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            graph.modules[_module_name(root, path)] = path
    for mod, path in graph.modules.items():
        _scan(graph, mod, path, imports=True)
    for d in extra_dirs:
        for path in sorted((root / d).rglob("*.py")) if (root / d).is_dir() else ():
            _scan(graph, None, path, imports=False)
    return graph


def _owner(graph: Graph, target: str) -> str | None:
    """The internal module an import of ``target`` loads (its longest known prefix)."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        name = ".".join(parts[:k])
        if name in graph.modules:
            return name
    return None


def _edges(graph: Graph) -> dict[str, list[tuple[str, Import]]]:
    out: dict[str, list[tuple[str, Import]]] = {m: [] for m in graph.modules}
    for imp in graph.imports:
        if graph.is_internal(imp.target):
            dst = _owner(graph, imp.target)
            if dst is not None and dst != imp.importer:
                out[imp.importer].append((dst, imp))
    return out


def _stage(mod: str) -> int | None:
    if mod in STAGES:
        return STAGES[mod]
    parts = mod.split(".")
    for k in range(len(parts) - 1, 1, -1):  # a module's package; never the bare root
        s = STAGES.get(".".join(parts[:k]))
        if s is not None:
            return s
    return None


def _in(mod: str, prefixes) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in prefixes)


def find_unresolved(graph: Graph) -> list[str]:
    # a target is what "import X", "from X import ..." or import_module("X") names: a module
    return [f"{imp.where()}: imports {imp.target}, which is no module of "
            f"{'/'.join(graph.packages)}"
            for imp in graph.imports
            if graph.is_internal(imp.target) and imp.target not in graph.modules]


def find_cycles(graph: Graph) -> list[str]:
    """Import cycles (Tarjan's strongly connected components), each with one import site per
    edge of a cycle through it."""
    edges = _edges(graph)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    sccs: list[list[str]] = []

    def visit(v: str) -> None:  # recursion depth is bounded by the number of modules
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w, _ in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    out = []
    for comp in sccs:
        cycle = _one_cycle(edges, set(comp), comp[0])
        sites = "; ".join(f"{imp.where()} imports {dst}" for dst, imp in cycle)
        out.append(f"import cycle {' -> '.join([*(imp.importer for _, imp in cycle), comp[0]])}"
                   f" ({sites})")
    return out


def _one_cycle(edges, comp: set[str], start: str) -> list[tuple[str, Import]]:
    """A shortest cycle from ``start`` back to it inside one component (breadth first)."""
    prev: dict[str, tuple[str, Import]] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w, imp in edges[v]:
                if w not in comp:
                    continue
                if w == start:
                    path = [(w, imp)]
                    while v != start:
                        pv, pimp = prev[v]
                        path.append((v, pimp))
                        v = pv
                    return path[::-1]
                if w not in prev:
                    prev[w] = (v, imp)
                    nxt.append(w)
        frontier = nxt
    raise AssertionError("no cycle in a strongly connected component")  # pragma: no cover


def find_upward(graph: Graph) -> list[str]:
    bad = []
    for mod in sorted(graph.modules):
        if mod.split(".")[0] == "torchsss" and _stage(mod) is None:
            bad.append(f"{graph.rel(mod)}: {mod} has no stage in STAGES (tests/test_layers.py)")
    for src, out in _edges(graph).items():
        s = _stage(src)
        for dst, imp in out:
            d = _stage(dst)
            if s is not None and d is not None and d > s:
                bad.append(f"{imp.where()}: {src} (stage {s}) imports {imp.target} (stage {d}), "
                           "a higher stage")
    return bad


def find_cli_imports(graph: Graph) -> list[str]:
    return [f"{imp.where()}: {src} imports {imp.target}; only the CLI may import torchsss.cli"
            for src, out in _edges(graph).items() if not _in(src, CLI)
            for dst, imp in out if _in(dst, ("torchsss.cli",))]


def _loads(graph: Graph, target: str) -> list[str]:
    """The internal modules that importing ``target`` runs: its packages' ``__init__`` too."""
    owner = _owner(graph, target)
    if owner is None:
        return []
    parts = owner.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts) + 1)
            if ".".join(parts[:k]) in graph.modules]


def find_rig_torch(graph: Graph) -> list[str]:
    """rig importing torch, or a torchsss module other than RIG_MAY_IMPORT, or one of those
    whose closure (every import, lazy ones too, and the packages' ``__init__``) reaches torch."""
    by_mod: dict[str, list[Import]] = {}
    for imp in graph.imports:
        by_mod.setdefault(imp.importer, []).append(imp)

    def torch_path(start: str) -> list[Import] | None:
        seen, todo = {start}, [(start, [])]
        while todo:
            mod, path = todo.pop()
            for imp in by_mod.get(mod, ()):
                if imp.target.split(".")[0] == "torch":
                    return [*path, imp]
                for m in _loads(graph, imp.target):
                    if m not in seen:
                        seen.add(m)
                        todo.append((m, [*path, imp]))
        return None

    bad = []
    for imp in graph.imports:
        if imp.importer.split(".")[0] != "rig":
            continue
        top = imp.target.split(".")[0]
        if top == "torch":
            bad.append(f"{imp.where()}: rig module {imp.importer} imports {imp.target}")
        elif top == "torchsss":
            owner = _owner(graph, imp.target)
            if owner is None or not (owner in RIG_MAY_IMPORT or imp.target in RIG_MAY_IMPORT):
                bad.append(f"{imp.where()}: rig module {imp.importer} imports {imp.target}; rig "
                           f"may import only {', '.join(RIG_MAY_IMPORT)} of torchsss")
                continue
            for m in _loads(graph, imp.target):
                path = torch_path(m)
                if path is not None:
                    chain = ", ".join(f"{p.where()} imports {p.target}" for p in path)
                    bad.append(f"{imp.where()}: rig module {imp.importer} imports {imp.target}, "
                               f"which reaches torch ({chain})")
    return bad


def find_private(graph: Graph) -> list[str]:
    out = []
    for file, line, name in sorted(set(graph.private_uses)):
        mod = name.rsplit(".", 1)[0]
        out.append(f"{file}:{line}: uses {name}, a private name of {mod}")
    return out


# ---------------------------------------------------------------------------------------------
# The rules on this repository


@pytest.fixture(scope="module")
def graph() -> Graph:
    return build_graph(ROOT)


def _report(problems: list[str]) -> str:
    return f"{len(problems)} violation(s):\n" + "\n".join(problems)


def test_graph_is_complete(graph):
    assert {"torchsss.io.files", "torchsss.physics.montecarlo", "torchsss.cli", "rig.session",
            "rig.cli"} <= set(graph.modules)
    assert any(i.importer == "rig.session" and i.target == "torchsss.io.files"
               for i in graph.imports)


def test_imports_resolve(graph):
    problems = find_unresolved(graph)
    assert not problems, _report(problems)


def test_no_import_cycle(graph):
    problems = find_cycles(graph)
    assert not problems, _report(problems)


def test_no_upward_import(graph):
    problems = find_upward(graph)
    assert not problems, _report(problems)


def test_library_never_imports_cli(graph):
    problems = find_cli_imports(graph)
    assert not problems, _report(problems)


def test_rig_never_imports_torch(graph):
    problems = find_rig_torch(graph)
    assert not problems, _report(problems)


def test_importing_rig_loads_no_torch(graph):
    mods = sorted(m for m in graph.modules if m.split(".")[0] == "rig"
                  and not m.endswith("__main__"))  # rig.__main__ runs the CLI
    code = (f"import importlib, sys\nfor m in {mods!r}:\n    importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"importing every rig module loads {r.stdout.strip()}"


def test_no_private_name_across_modules(graph):
    problems = find_private(graph)
    assert not problems, _report(problems)


# ---------------------------------------------------------------------------------------------
# The checker on made-up trees: each rule fires, with file, line and module


def _tree(tmp_path: Path, files: dict[str, str]) -> Graph:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        for d in [tmp_path / pkg, *(q for q in (tmp_path / pkg).rglob("*") if q.is_dir())]:
            if d.is_dir() and not (d / "__init__.py").exists():
                (d / "__init__.py").write_text("")
    return build_graph(tmp_path)


class TestChecker:
    def test_cycle_through_a_lazy_import(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/fit/loop.py": "from torchsss.fit.report import write\n",
            "torchsss/fit/report.py": "def f():\n    from . import loop\n",
            "torchsss/fit/evaluate.py": "",
        })
        (msg,) = find_cycles(g)
        assert "torchsss.fit.loop -> torchsss.fit.report -> torchsss.fit.loop" in msg
        assert "torchsss/fit/loop.py:1 imports torchsss.fit.report" in msg
        assert "torchsss/fit/report.py:2 imports torchsss.fit.loop" in msg

    def test_package_init_cycle(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/model/__init__.py": "from torchsss.model.prior import Prior\n",
            "torchsss/model/prior.py": "from torchsss.model import build\n",
        })
        (msg,) = find_cycles(g)
        assert "torchsss/model/prior.py:1 imports torchsss.model" in msg

    def test_upward(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/physics/dipole.py": "import math\n\ndef f():\n"
                                          "    from ..geometry.atlas import Atlas\n",
            "torchsss/geometry/atlas.py": "from torchsss.physics import dipole\n"
                                          "from torchsss.geometry import mesh\n",
            "torchsss/geometry/mesh.py": "",
            "torchsss/newstage/x.py": "",
        })
        bad = find_upward(g)
        assert ("torchsss/physics/dipole.py:4: torchsss.physics.dipole (stage 1) imports "
                "torchsss.geometry.atlas (stage 2), a higher stage") in bad
        assert any("torchsss.newstage.x has no stage" in b for b in bad)
        assert len(bad) == 3  # the package torchsss.newstage and its module x, and dipole

    def test_library_imports_cli(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/demo.py": "def run():\n    from torchsss.cli.export import export\n",
            "torchsss/cli/export.py": "from torchsss.cli import CLIError\n",
            "torchsss/__main__.py": "from torchsss.cli import main\n",
        })
        assert find_cli_imports(g) == [
            "torchsss/demo.py:2: torchsss.demo imports torchsss.cli.export; only the CLI may "
            "import torchsss.cli"]

    def test_rig_and_torch(self, tmp_path):
        g = _tree(tmp_path, {
            "rig/a.py": "def f():\n    import torch.nn\n",
            "rig/b.py": "from torchsss.io.files import atomic_path\n",
            "rig/c.py": "from torchsss.physics import dipole\n",
            "torchsss/io/__init__.py": "",
            "torchsss/io/files.py": "import os\n\ndef g():\n    from torchsss._checks import x\n",
            "torchsss/_checks.py": "import torch\n",
        })
        bad = find_rig_torch(g)
        assert "rig/a.py:2: rig module rig.a imports torch.nn" in bad
        assert any(b.startswith("rig/b.py:1: rig module rig.b imports torchsss.io.files, which "
                                "reaches torch (torchsss/io/files.py:4 imports torchsss._checks,"
                                " torchsss/_checks.py:1 imports torch)") for b in bad)
        assert any(b.startswith("rig/c.py:1: rig module rig.c imports torchsss.physics; rig may "
                                "import only") for b in bad)
        assert len(bad) == 3

    def test_private_names(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/render/relight.py": "def _bounds():\n    pass\n",
            "torchsss/render/view.py": ("from torchsss.render.relight import _bounds\n"
                                        "from torchsss.render import relight as r\n"
                                        "import torchsss.render.relight\n"
                                        "from torchsss import _checks\n"
                                        "r._bounds()\n"
                                        "torchsss.render.relight._bounds()\n"
                                        "_checks.check_edges\n"
                                        "r.__name__\n"),
            "torchsss/_checks.py": "",
            "scripts/bench.py": "from torchsss.fit import loop\nloop._merge({})\n",
            "torchsss/fit/loop.py": "def _merge(d):\n    return d\n",
        })
        assert find_private(g) == [
            "scripts/bench.py:2: uses torchsss.fit.loop._merge, a private name of "
            "torchsss.fit.loop",
            "torchsss/render/view.py:1: uses torchsss.render.relight._bounds, a private name of "
            "torchsss.render.relight",
            "torchsss/render/view.py:5: uses torchsss.render.relight._bounds, a private name of "
            "torchsss.render.relight",
            "torchsss/render/view.py:6: uses torchsss.render.relight._bounds, a private name of "
            "torchsss.render.relight",
        ]

    def test_unresolved(self, tmp_path):
        g = _tree(tmp_path, {
            "torchsss/demo.py": "from torchsss.transfer import build\nimport torchsss.fileio\n"
                                "from torchsss.io.files import atomic_write\n",
            "torchsss/io/files.py": "",
        })
        assert find_unresolved(g) == [
            "torchsss/demo.py:1: imports torchsss.transfer, which is no module of torchsss/rig",
            "torchsss/demo.py:2: imports torchsss.fileio, which is no module of torchsss/rig",
        ]
