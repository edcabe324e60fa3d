"""The package's layout is its architecture: subpackages by role, no import circles, two fences.

Reads every module's imports (module level and inside functions) with ``ast``; nothing is
imported. Fails on

- a cycle between modules of the package (``a`` imports ``b`` imports ... ``a``);
- ``pxr`` imported outside ``usdlattice/usd/``;
- PyVista, VTK, matplotlib or imageio imported outside ``usdlattice/qa/``;
- a subpackage importing one that sits above it in the pipeline
  (``solve`` must not import ``methods``, ``qa``, ``usd`` or the top-level job).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "usdlattice"

#: Which subpackages each may import (besides itself and the shared top-level modules).
ALLOWED = {
    "solve": set(),
    "usd": {"solve"},
    "methods": {"solve"},
    "qa": {"solve", "usd"},
    "batch": {"usd", "apply"},  # batch runs the apply job on many shots
}
#: Shared top-level modules any subpackage may import.
SHARED = {"usdlattice", "usdlattice.errors", "usdlattice.constants", "usdlattice.types"}
FENCES = {"dask": "batch", "distributed": "batch", "pxr": "usd", "pyvista": "qa", "vtk": "qa", "vtkmodules": "qa", "matplotlib": "qa",
          "imageio": "qa", "imageio_ffmpeg": "qa"}


def _module_name(path: Path, pkg: Path = PKG) -> str:
    rel = path.relative_to(pkg.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(dotted: str, pkg: Path) -> bool:
    """Whether ``dotted`` names a module or subpackage of the package rooted at ``pkg``."""
    parts = dotted.split(".")
    if parts[0] != pkg.name:
        return False
    base = pkg.parent.joinpath(*parts)
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _imports(path: Path, pkg: Path = PKG):
    """(absolute module name, line) of every import in ``path``."""
    name = _module_name(path, pkg)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            names = [f"{mod}.{a.name}" for a in node.names]
            # ``from pkg import module`` imports that module; ``from mod import name`` the module
            subs = [n for n in names if _is_module(n, pkg)]
            if len(subs) < len(names):
                yield mod, node.lineno
            for n in subs:
                yield n, node.lineno


def _modules():
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _graph():
    mods = _modules()
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        for imp, _ in _imports(p):
            if imp in mods and imp != m:
                graph[m].add(imp)
    return graph


def _cycles(graph):
    """Every strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _sub(mod: str):
    parts = mod.split(".")
    return parts[1] if len(parts) > 2 else None


def test_subpackages_exist_by_role():
    for sub in ALLOWED:
        assert (PKG / sub / "__init__.py").is_file(), sub
    top = sorted(p.stem for p in PKG.glob("*.py"))
    assert top == ["__init__", "__main__", "apply", "cli", "cli_batch", "constants",
                   "errors", "types"], top


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_cycle_detector_finds_a_cycle():
    # the check above can fail: a two-module circle and a three-module one are found
    g = {"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": set()}
    assert _cycles(g) == [["a", "b"], ["c", "d", "e"]]


def test_third_party_fences():
    bad = []
    for m, p in _modules().items():
        for imp, line in _imports(p):
            top = imp.split(".")[0]
            if top in FENCES and _sub(m) != FENCES[top]:
                bad.append(f"{p.relative_to(PKG.parent)}:{line} imports {imp} "
                           f"(only usdlattice/{FENCES[top]}/ may)")
    assert not bad, "\n".join(bad)


def test_subpackages_import_only_what_sits_below_them():
    bad = []
    mods = _modules()
    for m, p in mods.items():
        sub = _sub(m) if m.count(".") >= 1 and (PKG / m.split(".")[1]).is_dir() else None
        if sub is None:
            continue
        for imp, line in _imports(p):
            if imp not in mods or imp in SHARED:
                continue
            other = imp.split(".")[1] if imp.count(".") >= 1 else None
            if other == sub:
                continue
            if other not in ALLOWED.get(sub, set()):
                bad.append(f"{p.relative_to(PKG.parent)}:{line} ({sub}) imports {imp}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("source,expect", [
    ("from pxr import Usd\n", "pxr"),
    ("def f():\n    import matplotlib.pyplot as plt\n", "matplotlib.pyplot"),
    ("from ..usd import read\n", "usdlattice.usd.read"),
])
def test_import_reader_sees_lazy_and_relative_imports(tmp_path, source, expect):
    f = tmp_path / "usdlattice" / "solve" / "probe.py"
    f.parent.mkdir(parents=True)
    f.write_text(source)
    (tmp_path / "usdlattice" / "usd").mkdir()
    (tmp_path / "usdlattice" / "usd" / "read.py").write_text("")
    assert expect in [imp for imp, _ in _imports(f, tmp_path / "usdlattice")]


def test_readme_layout_table_names_every_module():
    """Documentation that matches the code: the README's layout table names every module
    of the package (by file name, in its subpackage's row) and every script and benchmark."""
    readme = (PKG.parent / "README.md").read_text()
    table = readme[readme.index("## Layout of the code"):readme.index("## Tests")]
    rows = {}
    for line in table.splitlines():
        if line.startswith("| `"):
            rows[line.split("|")[1].strip()] = line
    missing = []
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG.parent)
        if p.name in ("__init__.py", "__main__.py"):
            continue
        if len(rel.parts) == 2:      # top level: named in a row of its own
            ok = any(f"`{p.name}`" in r or f"`usdlattice/{p.name}`" in r for r in rows.values())
        else:
            key = next((k for k in rows if k.startswith(f"`usdlattice/{rel.parts[1]}/`")
                        or f"`usdlattice/{rel.parts[1]}/`" in k), None)
            ok = key is not None and f"`{p.name}`" in rows[key]
        if not ok:
            missing.append(str(rel))
    for folder in ("scripts", "benchmarks"):
        row = next((r for k, r in rows.items() if k.startswith(f"`{folder}/`")), "")
        missing += [f"{folder}/{p.name}" for p in sorted((PKG.parent / folder).glob("*.py"))
                    if f"`{p.name}`" not in row]
    assert not missing, "not in the README's layout table: " + ", ".join(missing)
