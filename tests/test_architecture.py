"""Import boundaries, read from the source with `ast` (nothing is imported, so no test passes by the
accident of what an earlier test imported):

- the engine (model, state, solver, contact, ... and every kernel module) never imports a driver
  (the lab layer, calibration, the CLI, rendering, run files, sweeps), nor the package root
  `warpfdem`, whose __init__ re-exports the lab layer: of warpfdem it imports only the engine;
- warpfdem's modules import each other without a cycle.

Edges are the `import` / `from ... import` statements anywhere in a file (module level and inside
functions; under `if TYPE_CHECKING:` left out). `from pkg import name` is an edge to `pkg.name` when
that is a module, else to `pkg`. An edge from a module to one of its own parent packages is left
out of the cycle check: Python has imported those before the module runs (such an edge reads an
attribute of a package that is already there, e.g. `from . import __version__`), so it cannot
order an import, and counting it would close a loop through every package __init__.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]

ENGINE = {f"warpfdem.{m}" for m in ("layout", "model", "state", "solver", "contact", "broad_phase", "contact_reference",
                                    "timestep", "linear", "memory", "materials", "mesh", "checkpoint", "device",
                                    "errors")}
DRIVERS = ("warpfdem.lab", "warpfdem.calibrate", "warpfdem.cli", "warpfdem.render", "warpfdem.io", "warpfdem.sweep")


def package_dirs() -> dict[str, Path]:
    """Folder of every package pyproject.toml installs (its package-dir mapping, else the dotted path)."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = conf.get("package-dir", {})
    out = {}
    for pkg in conf["packages"]:
        if pkg in mapping:
            out[pkg] = ROOT / mapping[pkg]
        else:
            parent, _, leaf = pkg.rpartition(".")
            out[pkg] = (ROOT / mapping[parent] / leaf) if parent in mapping else ROOT / pkg.replace(".", "/")
    return out


def modules() -> dict[str, Path]:
    """Dotted name -> source file of every module of the installed packages."""
    out = {}
    for pkg, folder in package_dirs().items():
        for path in sorted(folder.glob("*.py")):
            out[pkg if path.name == "__init__.py" else f"{pkg}.{path.stem}"] = path
    return out


def _is_type_checking(test) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports(name: str, path: Path, known) -> list[tuple[str, int]]:
    """(imported warpfdem module, line) of every import statement of one module."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []

    def visit(node):
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append((alias.name, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                base = ".".join(base + ([node.module] if node.module else []))
            else:
                base = node.module
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((sub if sub in known else base, node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    # `import warpfdem.lab.files` names its module; anything outside the packages is not an edge
    return [(target, line) for target, line in found if target in known]


def graph() -> dict[str, list[tuple[str, int]]]:
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def _is_driver(target: str) -> bool:
    return any(target == d or target.startswith(d + ".") or (d == "warpfdem.sweep" and target.startswith(d))
               for d in DRIVERS)


def engine_modules(known) -> list[str]:
    return sorted(m for m in known if m in ENGINE or m == "warpfdem.kernels" or m.startswith("warpfdem.kernels."))


def test_the_layout_is_what_the_test_reads():
    known = modules()
    missing = sorted(m for m in ENGINE if m not in known)
    assert not missing, f"engine modules not found (renamed? update ENGINE): {missing}"
    kernels = [m for m in known if m.startswith("warpfdem.kernels.")]
    assert len(kernels) >= 5 and "warpfdem.kernels.step" in kernels, kernels
    assert "warpfdem.lab.run" in known and "warpfdem.cli" in known


def test_the_engine_never_imports_a_driver():
    known = modules()
    edges = graph()
    engine = set(engine_modules(known))
    bad = []
    for m in sorted(engine):
        for target, line in edges[m]:
            if _is_driver(target):
                bad.append(f"{known[m].relative_to(ROOT)}:{line}: {m} imports {target} (a driver)")
            elif target == "warpfdem":
                bad.append(f"{known[m].relative_to(ROOT)}:{line}: {m} imports the package root warpfdem "
                           "(its __init__ imports the lab layer): import the module that defines the name")
            elif target not in engine:
                bad.append(f"{known[m].relative_to(ROOT)}:{line}: {m} imports {target}, which is not in the "
                           "engine (add it to ENGINE if it belongs there)")
    assert not bad, "\n".join(bad)


#: cycles of modules other people are splitting now, tolerated until they land (a cycle of any
#: other modules, or one of these reaching further, fails): warpfdem/xdmf.py's write_xdmf imports
#: read_run and cell_fields from warpfdem.io, which imports xdmf at module level
KNOWN_CYCLES = []  # none: the io <-> xdmf cycle of the run-file split went when xdmf.py took the derived fields


def _parents(m):
    parts = m.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def _next(edges):
    """The edges the cycle check follows: not to the module itself, nor to a parent package."""
    return {m: [(t, line) for t, line in out if t != m and t not in _parents(m)] for m, out in edges.items()}


def cycle_groups(edges) -> list[set[str]]:
    """The modules of each import cycle: the strongly connected components of more than one module."""
    nxt = _next(edges)
    index, low, on, stack, groups = {}, {}, set(), [], []

    def connect(m):  # Tarjan
        index[m] = low[m] = len(index)
        stack.append(m)
        on.add(m)
        for t, _ in nxt.get(m, ()):
            if t not in index:
                connect(t)
                low[m] = min(low[m], low[t])
            elif t in on:
                low[m] = min(low[m], index[t])
        if low[m] == index[m]:
            group = set()
            while True:
                t = stack.pop()
                on.discard(t)
                group.add(t)
                if t == m:
                    break
            if len(group) > 1:
                groups.append(group)

    for m in sorted(nxt):
        if m not in index:
            connect(m)
    return groups


def find_cycle(edges, within=None) -> list[tuple[str, str, int]] | None:
    """One import cycle (among the modules `within`, default all) as [(module, imported module, line), ...]."""
    nxt = _next(edges)
    if within is not None:
        nxt = {m: [(t, line) for t, line in out if t in within] for m, out in nxt.items() if m in within}
    state, stack = {}, []  # state: 1 on the current path, 2 done

    def dfs(m):
        state[m] = 1
        for t, line in nxt.get(m, ()):
            stack.append((m, t, line))
            if state.get(t) == 1:
                start = next(i for i, (a, _, _) in enumerate(stack) if a == t)
                return stack[start:]
            if t not in state:
                found = dfs(t)
                if found:
                    return found
            stack.pop()
        state[m] = 2
        return None

    for m in sorted(nxt):
        if m not in state:
            found = dfs(m)
            if found:
                return found
    return None


def test_no_import_cycle():
    known = modules()
    edges = graph()
    bad = []
    for group in cycle_groups(edges):
        if any(group <= allowed for allowed in KNOWN_CYCLES):
            continue
        cycle = find_cycle(edges, within=group)
        bad.append(" -> ".join(f"{a} ({known[a].relative_to(ROOT)}:{line})" for a, _, line in cycle)
                   + f" -> {cycle[0][0]}")
    assert not bad, "import cycles:\n" + "\n".join(bad)


def reaches(edges, start: str, target: str) -> list[str] | None:
    """The modules of one import path from `start` to `target` (any depth), or None."""
    nxt = _next(edges)
    seen, todo = {start: None}, [start]
    while todo:
        m = todo.pop()
        for t, _ in nxt.get(m, ()):
            if t not in seen:
                seen[t] = m
                todo.append(t)
    if target not in seen:
        return None
    path = [target]
    while seen[path[-1]] is not None:
        path.append(seen[path[-1]])
    return path[::-1]


def test_memory_does_not_reach_the_model():
    """The model <-> memory cycle stays broken: the estimate works on a Layout or Counts
    (warpfdem.layout), so memory imports neither model nor anything that imports it; model may
    import memory (finalize checks the estimate before allocating)."""
    edges = graph()
    for lower in ("warpfdem.memory", "warpfdem.layout"):
        path = reaches(edges, lower, "warpfdem.model")
        assert path is None, f"{lower} reaches warpfdem.model: {' -> '.join(path)}"
    assert "warpfdem.layout" in {t for t, _ in edges["warpfdem.memory"]}
    assert "warpfdem.memory" in {t for t, _ in edges["warpfdem.model"]}


def test_broad_phase_stands_below_contact():
    """contact.py's split: the broad phase imports no Contact; Contact uses the broad phase."""
    edges = graph()
    assert reaches(edges, "warpfdem.broad_phase", "warpfdem.contact") is None
    assert reaches(edges, "warpfdem.broad_phase", "warpfdem.model") is None
    assert "warpfdem.broad_phase" in {t for t, _ in edges["warpfdem.contact"]}


def test_the_cycle_check_sees_function_level_imports(tmp_path):
    """The check itself: a cycle closed by an import inside a function is reported."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import f\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n    return a\n")
    (pkg / "c.py").write_text("from . import __version__\n")  # a parent package: not an edge
    known = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py", "pkg.c": pkg / "c.py"}
    edges = {m: imports(m, p, known) for m, p in known.items()}
    assert edges["pkg.b"] == [("pkg.a", 2)] and edges["pkg.c"] == [("pkg", 1)]
    assert [(a, b) for a, b, _ in find_cycle(edges)] == [("pkg.a", "pkg.b"), ("pkg.b", "pkg.a")]
    assert cycle_groups(edges) == [{"pkg.a", "pkg.b"}]
    edges["pkg.b"] = []
    assert find_cycle(edges) is None and cycle_groups(edges) == []
