"""The package's import structure, read from the sources with ``ast`` (nothing is imported).

Rules (docs/architecture.md, "Layers and their files"):

- **Layers.** Every module of ``src/unpwc_svdlo`` belongs to one layer of :data:`LAYERS`
  (bottom first), and imports only from its own layer or the ones below. This holds for
  every import: those at a module's top level and those inside functions alike (a lazy
  import is still a dependency; keeping it lazy only defers its cost).
- **No cycle.** The graph of all those imports, within a layer too, has no cycle. An edge
  goes from the importing module to the module it names (``from unpwc_svdlo.x import y``
  names ``unpwc_svdlo.x.y`` when that is a module, else ``unpwc_svdlo.x``). The implicit
  import of a parent package that Python makes before a submodule is not an edge: a
  package's ``__init__`` that re-exports its submodules is their face, not a dependency
  of theirs.
- **Private stays private.** No module imports an ``_underscored`` name (a function,
  class or constant) from another module. A private *module* (``_ext``, ``_prefetch``,
  ``ops._checks``) is imported only from inside the package that holds it, and the
  compiled extension ``_C`` only by ``_ext``, which loads it.
- **Configs do not import datasets.** The configuration modules import no dataset module
  (the readers, the registry, the training pairs).
- ``train/__main__.py`` (``python -m unpwc_svdlo.train``, also under torchrun) is a
  command-line entry like ``cli.py``, so it sits in the CLI layer and calls the typer
  command; no module imports it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = "unpwc_svdlo"

# Bottom first. A name covers the module and everything under it, unless a longer name of
# another layer covers that part.
LAYERS = [
    ("kernels", ["unpwc_svdlo._C", "unpwc_svdlo._ext", "unpwc_svdlo._device",
                 "unpwc_svdlo.cpu_memory"]),
    ("ops", ["unpwc_svdlo.ops"]),
    ("geometry", ["unpwc_svdlo.geometry"]),
    ("data", ["unpwc_svdlo.data"]),
    ("model", ["unpwc_svdlo.model", "unpwc_svdlo.loading"]),
    ("core", ["unpwc_svdlo.registration", "unpwc_svdlo.estimator", "unpwc_svdlo.frames",
              "unpwc_svdlo.trajectory"]),
    ("eval", ["unpwc_svdlo.eval"]),
    ("train", ["unpwc_svdlo.train"]),
    ("api", ["unpwc_svdlo", "unpwc_svdlo.odometry", "unpwc_svdlo.adapt",
             "unpwc_svdlo.runners", "unpwc_svdlo.localmap", "unpwc_svdlo._prefetch",
             "unpwc_svdlo.progress", "unpwc_svdlo.viz"]),
    ("cli", ["unpwc_svdlo.cli", "unpwc_svdlo.cli_run", "unpwc_svdlo.cli_demo",
             "unpwc_svdlo.train.__main__"]),
]
CONFIGS = ["unpwc_svdlo.model.config", "unpwc_svdlo.train.config",
           "unpwc_svdlo.data.preprocess"]
DATASET_MODULES = ["unpwc_svdlo.data.registry", "unpwc_svdlo.data.kitti",
                   "unpwc_svdlo.data.folder", "unpwc_svdlo.data.ford", "unpwc_svdlo.data.apollo",
                   "unpwc_svdlo.data.recording", "unpwc_svdlo.data.rosbag",
                   "unpwc_svdlo.data.mcap_file", "unpwc_svdlo.data.ouster_pcap",
                   "unpwc_svdlo.train.pairs"]


def _modules() -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (file, is a package)}`` of every module under src/unpwc_svdlo."""
    out = {}
    for path in sorted((SRC / PKG).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if package else parts)] = (path, package)
    return out


MODULES = _modules()
KNOWN = set(MODULES) | {"unpwc_svdlo._C"}


def _imports(name: str) -> list[tuple[str, str | None, int]]:
    """``(target module, imported name or None, line)`` of every import of our package that
    module ``name`` makes, at any depth of its code."""
    path, package = MODULES[name]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names
                    if a.name == PKG or a.name.startswith(PKG + ".")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target != PKG and not target.startswith(PKG + "."):
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.append((sub, None, node.lineno) if sub in KNOWN
                           else (target, alias.name, node.lineno))
    return out


def _layer(name: str) -> int:
    best, found = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > best:
                best, found = len(p), i
    assert found is not None, f"{name} is in no layer of tests/test_structure.py"
    return found


def _edges() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in _imports(m) if t != m} for m in MODULES}


def test_every_module_is_in_a_layer():
    for name in MODULES:
        _layer(name)


def test_imports_point_down_the_layers():
    up = []
    for m in MODULES:
        for target, _, line in _imports(m):
            if _layer(target) > _layer(m):
                up.append(f"{MODULES[m][0].relative_to(SRC)}:{line} ({LAYERS[_layer(m)][0]}) "
                          f"imports {target} ({LAYERS[_layer(target)][0]})")
    assert not up, "imports pointing up the layers:\n" + "\n".join(up)


def test_the_module_graph_has_no_cycle():
    edges, state, cycles = _edges(), {}, []

    def visit(m, stack):
        state[m] = "open"
        for t in sorted(edges.get(m, ())):
            if state.get(t) == "open":
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t, stack + [t])
        state[m] = "done"

    for m in sorted(MODULES):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_no_private_name_crosses_a_module():
    bad = []
    for m in MODULES:
        for target, alias, line in _imports(m):
            where = f"{MODULES[m][0].relative_to(SRC)}:{line}"
            if alias is not None and alias.startswith("_") and not alias.startswith("__"):
                bad.append(f"{where} imports {alias} from {target}")
            parts = target.split(".")
            for i, part in enumerate(parts):
                if not part.startswith("_") or part.startswith("__"):
                    continue
                owner = ".".join(parts[:i])          # the package holding the private module
                inside = m == owner or m.startswith(owner + ".")
                if not inside or (part == "_C" and m != "unpwc_svdlo._ext"):
                    bad.append(f"{where} imports the private module {target}")
    assert not bad, "\n".join(bad)


def test_nothing_imports_a_main_module():
    bad = [f"{m} imports {t}" for m in MODULES for t, _, _ in _imports(m)
           if t.endswith(".__main__")]
    assert not bad


@pytest.mark.parametrize("config", CONFIGS)
def test_configs_import_no_dataset_module(config):
    bad = [t for t, _, _ in _imports(config)
           if any(t == d or t.startswith(d + ".") for d in DATASET_MODULES)]
    assert not bad, f"{config} imports {bad}"


def test_the_rules_see_the_imports_they_check():
    """Not vacuous: the parser finds the package's known edges, relative ones included."""
    edges = _edges()
    assert "unpwc_svdlo.data.kitti" in edges["unpwc_svdlo.data.registry"]
    assert "unpwc_svdlo.data.base" in edges["unpwc_svdlo.data.kitti"]
    assert "unpwc_svdlo.ops" in edges["unpwc_svdlo.data.preprocess"]
    assert "unpwc_svdlo._C" in edges["unpwc_svdlo._ext"]
    assert any("unpwc_svdlo.cli" == t for t in edges["unpwc_svdlo.train.__main__"])
