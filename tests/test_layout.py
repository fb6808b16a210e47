"""The package's shape, read from its imports with ``ast``: no import circle, the generic layers
import no system, and no module at the package root serves one system only (documented
public faces aside); and the committed checkpoints load by their registered kind."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "coco_core"
#: the layers every system builds on: they may reach a system only through the registry
GENERIC = (
    "generic",
    "cvx",
    "learn",
    "native",
    "systems.base",
    "systems",
    "status",
    "solvers",
    "checks",
    "files",
    "store",
)
GENERIC += ("progress", "threads", "layout", "evaluate", "commands")
#: documented public faces at the root that may serve one system (README: `from coco_core import
#: FreeFlyerConfig, Scene`, `from coco_core.control import Controller`, `python -m coco_core solve`,
#: whose default system is the free-flyer)
FACES = ("coco_core", "coco_core.control", "coco_core.__main__")


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict) -> set[str]:
    """Every coco_core module ``name`` imports, at module level or inside a function."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            subs = {f"{base}.{a.name}" for a in node.names}
            found |= subs
            if not subs <= set(modules):  # names from the package itself, not only its submodules
                found.add(base)
    return {m for m in found if m in modules and m != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10_000))
    try:
        for v in graph:
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)  # other tests rely on the interpreter's own limit
    return out


def _system_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[1] == "systems" and parts[2] != "base" else None


def test_the_import_graph_reads_what_it_should():
    """The reader finds known edges (so the checks below can fail)."""
    graph = _graph()
    assert "coco_core.systems.free_flyer.system" in graph["coco_core.control"]
    assert "coco_core.systems.base" in graph["coco_core.online.solver"]
    assert _circles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]


def test_no_import_circle():
    assert _circles(_graph()) == []


def test_the_generic_layers_import_no_system():
    bad = {}
    for name, deps in _graph().items():
        short = name.removeprefix("coco_core.")
        if short in GENERIC or any(short.startswith(f"{g}.") for g in GENERIC if g != "systems"):
            systems = sorted(d for d in deps if _system_of(d))
            if systems:
                bad[name] = systems
    assert bad == {}


def test_no_root_module_serves_one_system_only():
    """A module at the package root that imports exactly one system belongs under that system."""
    bad = {}
    for name, deps in _graph().items():
        if name.count(".") != 1 or name in FACES:
            continue
        systems = {_system_of(d) for d in deps} - {None}
        if len(systems) == 1:
            bad[name] = systems
    assert bad == {}


def test_the_checksum_command_writes_a_sidecar(tmp_path):
    path = tmp_path / "file.pt"
    path.write_bytes(b"not a checkpoint, only bytes to hash")
    cmd = [sys.executable, "-m", "coco_core.learn.checkpoint", "checksum", str(path)]
    subprocess.run(cmd, cwd=ROOT, check=True)
    assert (tmp_path / "file.pt.sha256").read_text().endswith("  file.pt\n")


CHECKPOINTS = sorted(p for p in (ROOT / "models").rglob("*.pt") if not p.name.endswith(".last.pt"))


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[str(p.relative_to(ROOT)) for p in CHECKPOINTS])
def test_every_committed_checkpoint_loads_by_its_kind(path):
    from coco_core.learn.checkpoint import STORAGE, load_predictor, read_checkpoint
    from coco_core.learn.protocols import kind_class, ranking_protocol

    model = load_predictor(path)
    assert type(model) is kind_class(STORAGE, read_checkpoint(path)["kind"])
    assert type(model).__module__ == "coco_core.systems.free_flyer.predictors"
    ranking_protocol(model)  # declares a way of ranking


def test_the_kind_registry():
    """One registry for both file formats: the kind names they share resolve per format; a
    second class for a kind, a class with no way of ranking and an unknown kind are refused."""
    from coco_core.generic.predictors import GlobalClassifier, Knn, Regression
    from coco_core.learn.protocols import KINDS, Ranker, ScoredRanker, kind_class, kinds, register
    from coco_core.systems.free_flyer.predictors import CocoCNN, KnnBaseline, RegressionBaseline

    assert kind_class("pt", "coco") is CocoCNN and kind_class("npz", "coco") is GlobalClassifier
    assert kind_class("pt", "regression") is RegressionBaseline
    assert kind_class("npz", "regression") is Regression
    assert kind_class("pt", "knn") is KnnBaseline and kind_class("npz", "knn") is Knn
    assert set(kinds("pt")) == {"coco", "fixed", "regression", "knn", "global"}
    assert {"coco", "groups", "regression", "knn", "ranked", "constant", "chain"} <= set(kinds("npz"))
    assert register(CocoCNN) is CocoCNN  # the same class again: a no-op
    with pytest.raises(ValueError, match="already registered by CocoCNN; give Impostor another kind"):
        register(type("Impostor", (CocoCNN,), {}))
    with pytest.raises(ValueError, match="npz predictor kind 'coco' is already registered"):
        register(type("Impostor", (GlobalClassifier,), {}))
    with pytest.raises(TypeError, match="NoWay declares no ranking protocol"):
        register(type("NoWay", (Ranker,), {"kind": "no-way", "storage": "npz"}))
    with pytest.raises(ValueError, match="needs a kind and a storage"):
        register(type("Nameless", (ScoredRanker,), {}))
    assert ("npz", "no-way") not in KINDS and ("pt", "no-way") not in KINDS
    with pytest.raises(KeyError, match="unknown pt predictor kind 'no such kind'; known: "):
        kind_class("pt", "no such kind")


def test_a_checkpoint_loads_with_only_the_checkpoint_module_imported():
    """The built-in kinds' module is imported on first lookup."""
    code = (
        "from coco_core.learn.checkpoint import load_predictor\n"
        "m = load_predictor('models/paper/fixed.pt')\n"
        "print(type(m).__module__, type(m).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["coco_core.systems.free_flyer.predictors", "FixedSizeCoco"]


def test_paths_anchored_at_the_repository_point_at_it():
    """Modules that find the repository from their own file still do after a move."""
    import coco_core.__main__ as cli
    import coco_core.control as control
    from coco_core.systems.free_flyer import closed_loop, coverage

    assert closed_loop.ROOT == ROOT and coverage.ROOT == ROOT
    for path in (cli.DEFAULT_MODEL, cli.SYSTEM_MODELS, control.DEFAULT_MODEL):
        assert path.is_relative_to(ROOT / "models") and path.exists(), path
