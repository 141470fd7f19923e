"""The dependency layers of docs/architecture.md (after ../shared/DESIGN.md), checked on the source.

Every import is read with `ast`: module level, inside functions, and under `if TYPE_CHECKING:`
alike, because an import hidden in a function is still a dependency. The test fails when
- a module imports from a higher layer;
- a module imports sideways, from another package of its own layer, without a listed reason;
- the module graph has a cycle;
- a module outside the simulator and outside the allow-list below reads the simulator's truth.
"""
from __future__ import annotations

import ast
import graphlib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

LAYERS: dict[str, int] = {
    "geometry": 1,
    "radar": 2,
    "store": 3,
    "db": 4, "cluster": 4,
    "sim": 5, "autolabel": 5, "detector": 5,
    "review": 6,
    "labeltool": 7,
    "radarlabel": 8,
}

# Sideways imports between packages of one layer: (importing package, imported package) -> why.
SIDEWAYS: dict[tuple[str, str], str] = {
    ("autolabel", "detector"): "the learned LiDAR BEV detector is the radar detector's network, anchors, "
                               "losses and decoder on a LiDAR raster (one network, not two)",
    ("autolabel", "sim"): "only the truth-reading modules listed in TRUTH_READERS: the buildup and "
                          "auto-label quality reports, truth import and LiDAR-detector training",
    ("detector", "sim"): "only evaluation against the simulator's truth (TRUTH_READERS)",
}

# The simulator's truth: the truth tables of a simulated drive and the LiDAR-time truth boxes,
# and their copy in the database.
TRUTH_MODULES = {"sim.truth", "sim.lidar_truth", "sim.world", "db.eval_truth"}

# Modules outside sim/ that may read the truth: evaluation, the oracle, truth import and the
# training of the LiDAR detector (its labels are the simulator's LiDAR-time truth).
TRUTH_READERS = {
    "autolabel.buildup_eval": "evaluation: buildup accuracy against truth (buildup-report)",
    "autolabel.quality": "evaluation: auto-label quality and the choice of thresholds on held-out drives",
    "autolabel.truth_import": "truth import: copies a simulated drive's truth into the DB",
    "autolabel.lidar_training": "LiDAR-detector training: labels from the simulator's LiDAR-time truth",
    "detector.evaluate": "evaluation: AP against labels or truth",
    "detector.view_data": "evaluation: the rerun view scores predictions against truth when asked",
    "review.oracle": "the oracle reviewer: answers as a careful person who knows the truth",
    "radarlabel.overlay_figures": "evaluation figure: truth outlines in the buildup overlay (simulated drives)",
}


@dataclass(frozen=True)
class Edge:
    src: str
    dst: str
    line: int

    def __str__(self) -> str:
        return f"{self.src} -> {self.dst} (line {self.line})"


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def source_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the layered packages under `root`."""
    out: dict[str, Path] = {}
    for pkg in LAYERS:
        for p in sorted((root / pkg).rglob("*.py")) if (root / pkg).is_dir() else []:
            out[_module_name(p, root)] = p
    return out


def _resolve(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_edges(root: Path = ROOT) -> list[Edge]:
    """Every import between modules of the layered packages, wherever in a file it stands."""
    modules = source_modules(root)
    edges: list[Edge] = []
    seen: set[tuple[str, str]] = set()
    for mod, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "lazy_import"
                    and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                targets = [node.args[0].value]   # radarlabel.lazy: a deferred import is still an import
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, path.name == "__init__.py", node)
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    targets.append(sub if sub in modules else base)
            for t in targets:
                # `import a.b.c` names a.b.c; keep the longest known module it starts with
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != mod and (mod, t) not in seen:
                    seen.add((mod, t))
                    edges.append(Edge(mod, t, node.lineno))
    return edges


def _pkg(mod: str) -> str:
    return mod.split(".")[0]


def layer_violations(edges: list[Edge]) -> list[str]:
    out = []
    for e in edges:
        a, b = _pkg(e.src), _pkg(e.dst)
        if a == b:
            continue
        if LAYERS[b] > LAYERS[a]:
            out.append(f"upward: {e} ({a} is layer {LAYERS[a]}, {b} is layer {LAYERS[b]})")
        elif LAYERS[b] == LAYERS[a] and (a, b) not in SIDEWAYS:
            out.append(f"sideways without a listed reason: {e}")
    return out


def truth_violations(edges: list[Edge]) -> list[str]:
    return [f"reads the simulator's truth: {e}" for e in edges
            if e.dst in TRUTH_MODULES and _pkg(e.src) != "sim" and e.src not in TRUTH_MODULES
            and e.src not in TRUTH_READERS]


def sideways_sim_violations(edges: list[Edge]) -> list[str]:
    """A sideways import into sim/ is allowed for truth readers only: the pipeline reads drives
    through store/, never through the simulator."""
    return [f"imports the simulator outside the truth readers: {e}" for e in edges
            if _pkg(e.dst) == "sim" and _pkg(e.src) in ("autolabel", "detector") and e.src not in TRUTH_READERS]


def cycle(edges: list[Edge]) -> list[str] | None:
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.src, set()).add(e.dst)
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        return list(exc.args[1])
    return None


@pytest.fixture(scope="module")
def edges() -> list[Edge]:
    return import_edges()


def test_every_package_is_layered() -> None:
    top = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    unlisted = top - set(LAYERS) - {"tests", "benchmarks", "scripts"}
    assert not unlisted, f"packages with no layer in tests/test_layers.py: {sorted(unlisted)}"


def test_the_reader_sees_imports_inside_functions(tmp_path: Path) -> None:
    (tmp_path / "geometry").mkdir()
    (tmp_path / "geometry" / "__init__.py").write_text("")
    (tmp_path / "geometry" / "a.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import db.x\n"
        "def f():\n    from labeltool import app\n    from . import b\n"
        "c = lazy_import('db.x')\n")
    (tmp_path / "geometry" / "b.py").write_text("")
    for pkg in ("db", "labeltool"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "db" / "x.py").write_text("")
    (tmp_path / "labeltool" / "app.py").write_text("import geometry.a\n")
    got = {(e.src, e.dst) for e in import_edges(tmp_path)}
    assert got == {("geometry.a", "db.x"), ("geometry.a", "labeltool.app"), ("geometry.a", "geometry.b"),
                   ("labeltool.app", "geometry.a")}
    assert len(layer_violations(import_edges(tmp_path))) == 2
    assert cycle(import_edges(tmp_path)) is not None


def test_no_upward_or_unlisted_sideways_import(edges: list[Edge]) -> None:
    bad = layer_violations(edges)
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_no_import_cycle(edges: list[Edge]) -> None:
    found = cycle(edges)
    assert found is None, "import cycle: " + " -> ".join(found or [])


def test_only_listed_modules_read_the_simulators_truth(edges: list[Edge]) -> None:
    bad = truth_violations(edges) + sideways_sim_violations(edges)
    assert not bad, "\n".join(bad)


def test_allow_lists_name_real_modules() -> None:
    modules = source_modules()
    stale = [m for m in list(TRUTH_READERS) + sorted(TRUTH_MODULES) if m not in modules]
    assert not stale, f"allow-list entries that are no module: {stale}"
