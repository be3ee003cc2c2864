"""The docs held to the code: the node's parameter table, the dataset formats and every relative link.

Each check reads the code at test time (the node's `parameter_specs()`, `neuroloc_ros.data.FORMATS`),
so a change of the code that the docs do not follow fails here with the name of what drifted: a
parameter (missing, extra, or a default that differs), a format, or a link.
"""

from __future__ import annotations

import math
import re
from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
NODE_PAGE = ROOT / "docs" / "node.md"
DATASETS_PAGE = ROOT / "docs" / "datasets.md"
LINKED_PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ROW = re.compile(r"^\|\s*`([^`|]+)`\s*\|([^|]*)\|")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def table_rows(text: str, header: str) -> dict[str, str]:
    """The rows of the table whose header line starts with `header`: first cell's `name` -> second cell."""
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.replace(" ", "").startswith(header.replace(" ", ""))]
    assert len(starts) == 1, f"expected one table headed {header!r}, found {len(starts)}"
    rows: dict[str, str] = {}
    for line in lines[starts[0] + 2 :]:
        if not line.startswith("|"):
            break
        match = ROW.match(line)
        assert match, f"a row without a `name` first cell: {line[:80]}"
        assert match[1] not in rows, f"{match[1]}: listed twice"
        rows[match[1]] = match[2].strip()
    return rows


def documented_default(cell: str) -> Any:
    """The default a table cell gives: its first `literal`, read as YAML (`[0.0, 1.0]`, `true`, `''`)."""
    match = re.search(r"`([^`]*)`", cell)
    if match is None:
        raise ValueError(f"no `literal` in {cell!r}")
    return yaml.safe_load(match[1]) if match[1] != "" else ""


def same_default(documented: Any, declared: Any) -> bool:
    """Equal value and type (a float parameter documented as `1` would be refused as an int by rclpy)."""
    if isinstance(declared, str) and Path(declared).is_absolute():
        # a path found at run time (the bundled model): the documented one ends the same way
        parts = PurePosixPath(str(documented)).parts
        return parts[-2:] == Path(declared).parts[-2:]
    if type(documented) is not type(declared):
        return False
    if isinstance(declared, float):
        return math.isclose(documented, declared, rel_tol=1e-12, abs_tol=0.0)
    if isinstance(declared, list):
        return len(documented) == len(declared) and all(
            same_default(a, b) for a, b in zip(documented, declared, strict=True)
        )
    return bool(documented == declared)


def parameter_drift(rows: dict[str, str], specs: list[tuple[str, Any]]) -> list[str]:
    """What differs between the documented table and the declared parameters, one line each."""
    declared = dict(specs)
    problems = [
        f"{name}: declared by the node (default {default!r}) but missing from docs/node.md"
        for name, default in specs
        if name not in rows
    ]
    problems += [
        f"{name}: in docs/node.md but not declared by the node (neuroloc_ros/node/params.py)"
        for name in rows
        if name not in declared
    ]
    for name, default in specs:
        if name not in rows:
            continue
        try:
            documented = documented_default(rows[name])
        except (ValueError, yaml.YAMLError) as exc:
            problems.append(f"{name}: its default in docs/node.md is not a `literal` ({exc})")
            continue
        if not same_default(documented, default):
            problems.append(
                f"{name}: docs/node.md says the default is {documented!r}, the node declares {default!r}"
            )
    return problems


def format_drift(rows: dict[str, str], formats: list[str]) -> list[str]:
    """Formats of FORMATS missing from the table, and formats the table lists that FORMATS lacks."""
    return [
        f"{name}: in neuroloc_ros.data.FORMATS but missing from docs/datasets.md"
        for name in formats
        if name not in rows
    ] + [
        f"{name}: in docs/datasets.md but not in neuroloc_ros.data.FORMATS"
        for name in rows
        if name not in formats
    ]


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """Relative links of a Markdown page whose file does not exist (anchors and URLs are not checked)."""
    problems = []
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.DOTALL)  # code blocks hold no links
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # http:, https:, mailto: ... and anchors within the page
        path = target.split("#", 1)[0]
        if not (page.parent / path).exists():
            problems.append(f"{page.relative_to(root)}: link to {target} (no such file)")
    return problems


def declared_parameters() -> list[tuple[str, Any]]:
    from neuroloc_ros.node.params import parameter_specs

    return [(spec.name, spec.default) for spec in parameter_specs()]


def test_the_node_page_lists_every_declared_parameter_with_its_default():
    rows = table_rows(NODE_PAGE.read_text(), "| parameter | default |")
    problems = parameter_drift(rows, declared_parameters())
    assert not problems, "docs/node.md drifted from the node's parameters:\n" + "\n".join(problems)


def test_the_datasets_page_lists_exactly_the_formats():
    from neuroloc_ros.data import FORMATS

    rows = table_rows(DATASETS_PAGE.read_text(), "| FORMAT | ROOT |")
    problems = format_drift(rows, list(FORMATS))
    assert not problems, "docs/datasets.md drifted from FORMATS:\n" + "\n".join(problems)


@pytest.mark.parametrize("page", LINKED_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_at_a_file(page):
    problems = broken_links(page)
    assert not problems, "\n".join(problems)


def test_the_readme_stays_short():
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines <= 300, f"README.md has {lines} lines; the reference belongs in docs/"


# The checks themselves: a drift is found and named.

TABLE = """\
| parameter | default | meaning |
|---|---|---|
| `alpha` | `8` | a |
| `beta` | `6.0` | b |
| `gamma` | `[0.0, 1.0]` (identity) | c |
| `path` | `share/x/models/demo.pt` (bundled) | d |
"""
SPECS = [("alpha", 8), ("beta", 6.0), ("gamma", [0.0, 1.0]), ("path", "/opt/ros/x/models/demo.pt")]


def test_an_agreeing_table_has_no_drift():
    assert parameter_drift(table_rows(TABLE, "| parameter | default |"), SPECS) == []


@pytest.mark.parametrize(
    ("specs", "named"),
    [
        ([*SPECS, ("refine_new", 3)], "refine_new: declared by the node"),
        (SPECS[1:], "alpha: in docs/node.md but not declared"),
        ([("alpha", 12), *SPECS[1:]], "alpha: docs/node.md says the default is 8, the node declares 12"),
        ([SPECS[0], ("beta", 6.5), *SPECS[2:]], "beta: docs/node.md says"),
        ([SPECS[0], ("beta", 6), *SPECS[2:]], "beta: docs/node.md says"),  # a float documented for an int
        ([*SPECS[:2], ("gamma", [0.0, 2.0]), SPECS[3]], "gamma: docs/node.md says"),
        ([*SPECS[:3], ("path", "/opt/other.pt")], "path: docs/node.md says"),
    ],
)
def test_a_parameter_drift_is_named(specs, named):
    problems = parameter_drift(table_rows(TABLE, "| parameter | default |"), specs)
    assert any(named in p for p in problems), problems


def test_a_format_drift_is_named():
    rows = {"7scenes": "", "gone": ""}
    problems = format_drift(rows, ["7scenes", "llff"])
    assert problems == [
        "llff: in neuroloc_ros.data.FORMATS but missing from docs/datasets.md",
        "gone: in docs/datasets.md but not in neuroloc_ros.data.FORMATS",
    ]


def test_a_broken_link_is_named(tmp_path):
    (tmp_path / "here.md").write_text("x")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](here.md) [anchor](#a) [web](https://example.org/x.md) [ok2](here.md#s)\n"
        "```sh\n[not a link](gone.md)\n```\n[bad](missing.md#part) ![img](pic.png)\n"
    )
    assert broken_links(page, tmp_path) == [
        "page.md: link to missing.md#part (no such file)",
        "page.md: link to pic.png (no such file)",
    ]
