"""The package's import graph, read with `ast`: files as nodes, imports as edges (function-level too).

docs/ARCHITECTURE.md draws the layers; these tests hold the code to them: no import cycle, and no
import from a lower layer to a higher one.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("msg_adapters", "neuroloc_ros")
BASEMENT = {"neuroloc_ros", "neuroloc_ros.errors"}
"""The package's version and its error type: every floor may import them."""
NODE_AND_BAG_TOOLS = (
    "neuroloc_ros.node",
    "neuroloc_ros.bag_eval",
    "neuroloc_ros.bag_scoring",
    "neuroloc_ros.replay",
    "neuroloc_ros.demo",
    "neuroloc_ros.ros_client",
    "neuroloc_ros.bench",
    "neuroloc_ros.cli",
)
TRAINING_AND_EVALUATION = ("neuroloc_ros.training", "neuroloc_ros.evaluation")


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
        (
            ("neuroloc_ros.model",),
            lambda n: inside(
                n,
                (
                    "neuroloc_ros.data",
                    "neuroloc_ros.modelfile",
                    "neuroloc_ros.export",
                    *TRAINING_AND_EVALUATION,
                    *NODE_AND_BAG_TOOLS,
                ),
            ),
            "the network is below data, the model file, training, evaluation, node and bag tools",
        ),
        (
            ("neuroloc_ros.modelfile",),
            lambda n: inside(
                n,
                ("neuroloc_ros.data", "neuroloc_ros.export", *TRAINING_AND_EVALUATION, *NODE_AND_BAG_TOOLS),
            ),
            "the model-file wing is below data, training, evaluation, node and bag tools",
        ),
        (
            ("neuroloc_ros.sitemap",),
            lambda n: inside(n, (*TRAINING_AND_EVALUATION, *NODE_AND_BAG_TOOLS)),
            "the site map's stages are below training, evaluation, node and bag tools",
        ),
    ]
    found = []
    for importer, imported in sorted((a, b) for a, targets in edges.items() for b in targets):
        for where, broken, rule in rules:
            if inside(importer, where) and broken(imported):
                found.append(f"{importer} -> {imported} ({rule})")
    for importer, names in sorted(external.items()):
        if inside(
            importer, ("msg_adapters", "neuroloc_ros.bags", "neuroloc_ros.model", "neuroloc_ros.modelfile")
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
    assert len(edges) > 50


def test_the_import_graph_has_no_cycle():
    edges, _ = import_graph()
    assert cycles(edges) == []


def test_no_import_climbs_to_a_higher_layer():
    edges, external = import_graph()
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
        ("neuroloc_ros/model/loss.py", "from neuroloc_ros.data import open_dataset", "the network is below"),
        ("neuroloc_ros/modelfile/reader.py", "from neuroloc_ros.node import params", "wing is below"),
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
