"""The architecture, held by a test: the import graph of the core (``qnet_addon``),
read from its source files, has no cycles and points one way,
``ui -> operators -> qnet_addon``; the core imports nothing from Blender or from
the layers above it; and importing the public API loads neither torch, numba nor bpy.

Every ``import`` statement counts, at module level and inside functions, absolute
and relative; ``from . import x`` counts as an import of the submodule ``x`` when
there is one.  The single allowed Blender import in the core is
``qnet_addon/io/blend_child.py``: a child-process entry point that imports bpy
inside a function, and that no core module imports.
"""
import ast
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

CORE = "qnet_addon"
#: What the core never imports: Blender, and the layers and folders above it.
FORBIDDEN = ("bpy", "mathutils", "operators", "ui", "samples", "bench", "tests")
#: The one core module that may import bpy (inside a function): a child-process entry point.
BLENDER_CHILD = "qnet_addon.io.blend_child"


def _module_files(package):
    """{dotted module name: path} of every .py file under ``ROOT/package``."""
    out = {}
    base = os.path.join(ROOT, package)
    for folder, dirs, files in os.walk(base):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(folder, f)
    return out


def _imports(name, path, known):
    """Dotted names ``name`` (at ``path``) imports, every statement at any depth, each with its line."""
    is_pkg = os.path.basename(path) == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)] if node.level > 1 else list(here)
                assert len(base) == len(here) - (node.level - 1), f"{path}:{node.lineno}: import above the top"
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            # `from pkg import sub` imports the submodule pkg.sub; `from pkg import name`, pkg itself.
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
            found += [(s, node.lineno) for s in subs]
            if len(subs) < len(node.names):
                found.append((mod, node.lineno))
    return found


def _resolve(target, known):
    """The module of ``known`` that ``target`` names (the longest known prefix), else None."""
    parts = target.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in known:
            return cand
    return None


def _graph(package):
    """{module: {imported module of the package: first line}}, and {module: [(outside name, line)]}."""
    files = _module_files(package)
    edges, outside = {}, {}
    for name, path in files.items():
        edges[name], outside[name] = {}, []
        for target, line in _imports(name, path, files):
            mod = _resolve(target, files)
            if mod is None:
                outside[name].append((target, line))
            elif mod != name:
                edges[name].setdefault(mod, line)
    return files, edges, outside


def _cycles(edges):
    """Strongly connected components with more than one module (Tarjan), each as one cycle path."""
    graph = {a: list(bs) for a, bs in edges.items()}
    index, low, stack, on, comps = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                comps.append(comp)

    sys.setrecursionlimit(max(1000, sys.getrecursionlimit()))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_one_cycle(graph, sorted(c)) for c in comps]


def _one_cycle(graph, comp):
    """A path ``a -> b -> ... -> a`` inside the component (for the failure message)."""
    members, start = set(comp), comp[0]
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in graph[v]:
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return list(reversed(path)) + [start]
                if w in members and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def _describe(cycle, edges):
    return " -> ".join(f"{a} (line {edges[a][b]})" for a, b in zip(cycle, cycle[1:])) + f" -> {cycle[-1]}"


# --------------------------------------------------------------------------
# the graph builder itself
# --------------------------------------------------------------------------

def test_the_graph_sees_every_kind_of_import(tmp_path, monkeypatch):
    """Module-level and function-level, absolute and relative, and `from . import sub`."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n    return b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("import os\nfrom .. import c, f\n")
    (pkg / "c.py").write_text("def g():\n    import pkg.a\n    import bpy\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", str(tmp_path))
    files, edges, outside = _graph("pkg")
    assert set(files) == {"pkg", "pkg.a", "pkg.sub", "pkg.sub.b", "pkg.c"}
    assert set(edges["pkg"]) == {"pkg.a"}
    assert set(edges["pkg.a"]) == {"pkg.sub.b"}                  # the submodule, inside a function
    assert set(edges["pkg.sub.b"]) == {"pkg.c", "pkg"}           # a submodule, and a name of the package
    assert set(edges["pkg.c"]) == {"pkg.a"}
    assert ("bpy", 3) in outside["pkg.c"] and ("os", 1) in outside["pkg.sub.b"]
    cycles = _cycles(edges)
    assert len(cycles) == 1 and set(cycles[0]) <= {"pkg", "pkg.a", "pkg.sub.b", "pkg.c"}
    assert cycles[0][0] == cycles[0][-1] and len(cycles[0]) >= 3
    text = _describe(cycles[0], edges)
    assert text.count(" -> ") == len(cycles[0]) - 1 and "(line " in text


# --------------------------------------------------------------------------
# the core
# --------------------------------------------------------------------------

def test_the_core_has_no_import_cycles():
    _, edges, _ = _graph(CORE)
    cycles = _cycles(edges)
    assert not cycles, "import cycles in the core:\n" + "\n".join(_describe(c, edges) for c in cycles)


def _top(name):
    return name.split(".")[0]


def test_the_core_imports_nothing_from_blender_or_above():
    files, edges, outside = _graph(CORE)
    bad = [f"{m} imports {t} (line {line})" for m in sorted(outside) for t, line in outside[m]
           if _top(t) in FORBIDDEN and m != BLENDER_CHILD]
    assert not bad, "the core imports Blender or a layer above it:\n" + "\n".join(bad)
    # The child-process entry point imports bpy only inside a function ...
    tree = ast.parse(open(files[BLENDER_CHILD], encoding="utf-8").read())
    top_level = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert all(_top(a.name) not in FORBIDDEN for n in top_level if isinstance(n, ast.Import) for a in n.names)
    assert all(n.level or _top(n.module) not in FORBIDDEN for n in top_level if isinstance(n, ast.ImportFrom))
    assert any(_top(t) == "bpy" for t, _ in outside[BLENDER_CHILD])
    # ... and nothing in the core imports it (it runs as a child process, by path).
    users = [m for m, targets in edges.items() if BLENDER_CHILD in targets]
    assert users == [], f"core modules import the Blender child entry point: {users}"


def test_the_blender_layers_point_one_way():
    """ui -> operators -> qnet_addon: operators never import ui; the core imports neither."""
    for layer, never in (("operators", ("ui",)), (CORE, ("operators", "ui"))):
        files = _module_files(layer)
        assert files, layer
        for name, path in files.items():
            for target, line in _imports(name, path, files):
                assert _top(target) not in never, f"{name} imports {target} (line {line})"


def test_importing_the_public_api_loads_no_torch_numba_or_bpy():
    """The facade is cheap: torch, numba and bpy load only when a computation needs them.
    (``march`` brings the DDA module, whose compiled backend is numba.)"""
    code = ("import sys, qnet_addon\n"
            "heavy = lambda: sorted(m for m in ('torch', 'numba', 'bpy', 'mathutils') if m in sys.modules)\n"
            "qnet_addon.fit, qnet_addon.load_proxy, qnet_addon.Volume, qnet_addon.CameraSpec, qnet_addon.Proxy\n"
            "print(heavy())\n"
            "qnet_addon.march\n"
            "print(heavy())\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    facade, with_march = r.stdout.split("\n")[:2]
    assert facade == "[]", facade
    assert with_march in ("[]", "['numba']"), with_march
