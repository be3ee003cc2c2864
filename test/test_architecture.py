"""The package's import graph, read with `ast`: files as nodes, imports as edges (function-level too).

docs/ARCHITECTURE.md draws the layers (LAYERS below, from the bottom up); these tests hold the code
to them: every module in a layer, no import cycle, and no import from a lower layer to a higher one
(0 arrows back up).
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("msg_adapters", "neuroloc_ros")
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "the basement",
        (
            "neuroloc_ros",  # the package's version (its __init__ alone, not the packages below it)
            "neuroloc_ros.errors",
            "neuroloc_ros.files",
            "neuroloc_ros.argtypes",
            "neuroloc_ros.interrupt",
            "neuroloc_ros.resources",
        ),
    ),
    ("the adapters, bags and grid", ("msg_adapters", "neuroloc_ros.bags", "neuroloc_ros.gridspec")),
    ("the network", ("neuroloc_ros.model",)),
    ("the checkpoint", ("neuroloc_ros.checkpoint",)),
    ("the model file", ("neuroloc_ros.modelfile",)),
    ("datasets and synthetic scenes", ("neuroloc_ros.data", "neuroloc_ros.synth")),
    ("structure from motion (capture)", ("neuroloc_ros.capture",)),
    ("the site map", ("neuroloc_ros.sitemap",)),
    ("evaluation", ("neuroloc_ros.evaluation",)),
    (
        "training, export and saliency",
        ("neuroloc_ros.training", "neuroloc_ros.export", "neuroloc_ros.saliency"),
    ),
    ("the node", ("neuroloc_ros.node", "neuroloc_ros.ros_client")),
    (
        "the bag tools",
        ("neuroloc_ros.bag_scoring", "neuroloc_ros.bag_eval", "neuroloc_ros.replay", "neuroloc_ros.demo"),
    ),
    ("benchmarks and the CLI", ("neuroloc_ros.bench", "neuroloc_ros.cli")),
)
"""docs/ARCHITECTURE.md's layers from the bottom up: a module may import its own layer and those below."""
BASEMENT = set(LAYERS[0][1])
"""The version, the error type and the file helpers: every floor but msg_adapters may import them."""


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the packages by its dotted name (a package's `__init__.py` by the package's)."""
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _imported_names(tree: ast.AST, name: str, is_package: bool) -> Iterator[str]:
    """Dotted names each import statement of a module brings in (`from a import b` gives a and a.b)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            yield module
            yield from (f"{module}.{alias.name}" for alias in node.names)


def import_graph(root: Path = ROOT) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(edges between the packages' modules, the top-level names of everything else each imports)."""
    files = module_files(root)
    edges: dict[str, set[str]] = {name: set() for name in files}
    external: dict[str, set[str]] = {name: set() for name in files}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for imported in _imported_names(tree, name, path.name == "__init__.py"):
            if imported in files:
                if imported != name:
                    edges[name].add(imported)
            elif imported.split(".")[0] not in PACKAGES:
                external[name].add(imported.split(".")[0])
    return edges, external


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The graph's strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(edges[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def floors(edges: dict[str, set[str]]) -> dict[str, int]:
    """Each module's floor in an acyclic graph: 0 without imports, else 1 + its highest import's."""
    result: dict[str, int] = {}

    def floor(node: str) -> int:
        if node not in result:
            result[node] = 1 + max((floor(n) for n in edges[node]), default=-1)
        return result[node]

    for node in edges:
        floor(node)
    return result


def inside(name: str, prefixes: tuple[str, ...]) -> bool:
    """Whether a dotted module name is one of `prefixes` or inside one of them."""
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def layer_of(name: str) -> int | None:
    """The index in LAYERS of a module's layer (None: a module no layer names)."""
    if name == "neuroloc_ros":
        return 0
    for index, (_, prefixes) in enumerate(LAYERS):
        if inside(name, tuple(p for p in prefixes if p != "neuroloc_ros")):
            return index
    return None


def unplaced(edges: dict[str, set[str]]) -> list[str]:
    """Modules that no layer of LAYERS holds (each must be placed, or the layer check misses it)."""
    return sorted(n for n in edges if layer_of(n) is None)


def arrows_up(edges: dict[str, set[str]]) -> list[str]:
    """Every import from a layer to a higher one, as 'importer -> imported (lower layer is below higher)'."""
    found = []
    for importer, imported in sorted((a, b) for a, targets in edges.items() for b in targets):
        low, high = layer_of(importer), layer_of(imported)
        if low is not None and high is not None and high > low:
            found.append(
                f"{importer} -> {imported} ({LAYERS[low][0]} is below {LAYERS[high][0]}: an arrow back up)"
            )
    return found


def layer_violations(edges: dict[str, set[str]], external: dict[str, set[str]]) -> list[str]:
    """Every import that breaks a rule of docs/ARCHITECTURE.md, as 'importer -> imported (rule)'."""
    rules: list[tuple[tuple[str, ...], Callable[[str], bool], str]] = [
        (
            ("msg_adapters",),
            lambda n: n.startswith("neuroloc_ros"),
            "msg_adapters imports nothing from neuroloc_ros",
        ),
        (
            ("neuroloc_ros.bags",),
            lambda n: (
                n.startswith("neuroloc_ros") and not inside(n, ("neuroloc_ros.bags",)) and n not in BASEMENT
            ),
            "the bags wing is the ground floor",
        ),
    ]
    found = []
    for importer, imported in sorted((a, b) for a, targets in edges.items() for b in targets):
        for where, broken, rule in rules:
            if inside(importer, where) and broken(imported):
                found.append(f"{importer} -> {imported} ({rule})")
    found.extend(arrows_up(edges))
    for importer, names in sorted(external.items()):
        if inside(
            importer,
            (
                "msg_adapters",
                "neuroloc_ros.bags",
                "neuroloc_ros.model",
                "neuroloc_ros.checkpoint",
                "neuroloc_ros.modelfile",
            ),
        ):
            found.extend(
                f"{importer} -> {n} (no ROS client below the node)" for n in sorted(names) if n == "rclpy"
            )
    return found


def test_the_graph_is_read_from_the_sources():
    edges, external = import_graph()
    assert "neuroloc_ros.modelfile.contract" in edges["neuroloc_ros.modelfile.reader"]
    assert "neuroloc_ros.modelfile.build" in edges["neuroloc_ros.export"]  # a function-level import
    assert "rclpy" in external["neuroloc_ros.node.neuroloc_node"]
    assert "neuroloc_ros.files" in edges["neuroloc_ros.model.resnet"]
    assert len(edges) > 50


def test_a_module_outside_every_layer_is_found(tmp_path):
    (tmp_path / "neuroloc_ros").mkdir()
    (tmp_path / "neuroloc_ros" / "__init__.py").write_text("")
    (tmp_path / "neuroloc_ros" / "newcomer.py").write_text("")
    (tmp_path / "msg_adapters").mkdir()
    edges, _ = import_graph(tmp_path)
    assert unplaced(edges) == ["neuroloc_ros.newcomer"]


def test_the_import_graph_has_no_cycle():
    edges, _ = import_graph()
    assert cycles(edges) == []


def test_every_module_has_a_layer():
    edges, _ = import_graph()
    assert unplaced(edges) == []


def test_no_import_climbs_to_a_higher_layer():
    edges, external = import_graph()
    assert arrows_up(edges) == []  # 0 arrows back up, function-level imports counted
    assert layer_violations(edges, external) == []


def test_the_model_file_wing_imports_only_downwards():
    edges, _ = import_graph()
    wing = {
        n: {m for m in t if m.startswith("neuroloc_ros.modelfile.")}
        for n, t in edges.items()
        if n.startswith("neuroloc_ros.modelfile.")
    }
    level = floors(wing)
    assert level["neuroloc_ros.modelfile.contract"] == 0
    assert max(level.values()) <= 3


@pytest.mark.parametrize(
    ("importer", "line", "rule"),
    [
        (
            "msg_adapters/pose.py",
            "from neuroloc_ros.errors import NeuroLocError",
            "msg_adapters imports nothing",
        ),
        ("neuroloc_ros/bags/types.py", "from neuroloc_ros.gridspec import GridSpec", "ground floor"),
        ("neuroloc_ros/model/loss.py", "import rclpy", "no ROS client"),
        (
            "neuroloc_ros/model/loss.py",
            "from neuroloc_ros.data import open_dataset",
            "the network is below datasets",
        ),
        (
            "neuroloc_ros/modelfile/reader.py",
            "from neuroloc_ros.node import params",
            "the model file is below",
        ),
        # the two arrows issue 27 removed, as function-level imports
        (
            "neuroloc_ros/model/resnet.py",
            "from neuroloc_ros.checkpoint import load_checkpoint",
            "the network is below the checkpoint",
        ),
        (
            "neuroloc_ros/checkpoint.py",
            "from neuroloc_ros.modelfile.contract import METADATA_FILE",
            "the checkpoint is below the model file",
        ),
        ("neuroloc_ros/sitemap/build.py", "from neuroloc_ros.training import cli", "the site map is below"),
        ("neuroloc_ros/files.py", "from neuroloc_ros.model import config", "the basement is below"),
    ],
)
def test_a_bad_import_is_found(tmp_path, importer, line, rule):
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            target = tmp_path / path.relative_to(ROOT)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(path.read_text())
    bad = tmp_path / importer
    bad.write_text(bad.read_text() + f"\n\ndef _late() -> None:\n    {line}\n")
    edges, external = import_graph(tmp_path)
    assert any(rule in v for v in layer_violations(edges, external))


def test_a_cycle_is_found(tmp_path):
    for path in (ROOT / "neuroloc_ros" / "modelfile").rglob("*.py"):
        target = tmp_path / path.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(path.read_text())
    contract = tmp_path / "neuroloc_ros/modelfile/contract.py"
    contract.write_text(contract.read_text() + "\nfrom neuroloc_ros.modelfile.build import write_model\n")
    (tmp_path / "msg_adapters").mkdir()
    edges, _ = import_graph(tmp_path)
    assert any(
        {"neuroloc_ros.modelfile.build", "neuroloc_ros.modelfile.contract"} <= set(c) for c in cycles(edges)
    )
