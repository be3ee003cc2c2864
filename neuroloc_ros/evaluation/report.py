"""The evaluation report every evaluator writes: one call, the same files, the same table.

Usage (from `neuroloc eval`, `neuroloc bag-eval`, `neuroloc replay`)::

    from neuroloc_ros.evaluation.metrics import FrameResults
    from neuroloc_ros.evaluation.report import write_report

    frames = FrameResults(timestamps_ns, sequence, true_position, true_orientation,
                          pred_position, pred_orientation, true_grid_index, pred_grid_index,
                          extra={"latency_ms": latency})
    summary = write_report(out_dir, frames, scene="stairs", baselines={"retrieval": other})

Files written into out_dir:
- report.json: {"scene", "meta", "methods": {name: summarize(...) + "per_sequence"}}; the method
  evaluated comes first, then the baselines (the returned dict is the same content);
- per_frame.csv: one row per frame (sequence, timestamp_ns, true and predicted pose, errors, grid
  indices, extra columns, and each baseline's errors);
- pred.tum, gt.tum: TUM trajectories `t x y z qx qy qz qw` (t in seconds), in frame order;
- report.png: top-down trajectory (the two axes along which the true positions spread most),
  predicted against true, and the translation and rotation errors over the frames;
- table.txt: the paper-format table (median m, deg per method), also printed unless print_table=False.
"""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from msg_adapters.pose import wxyz_to_xyzw
from neuroloc_ros.data.base import metric_units
from neuroloc_ros.evaluation.metrics import (
    THRESHOLDS,
    FrameResults,
    error_summary,
    per_frame_errors,
    summarize,
    threshold_name,
    uncertainty_summary,
)

LOG = logging.getLogger(__name__)
FILES = ("report.json", "per_frame.csv", "pred.tum", "gt.tum", "report.png", "table.txt")


def write_report(
    out_dir: Path,
    result: FrameResults,
    *,
    scene: str,
    method: str = "NeuroLoc",
    baselines: Mapping[str, FrameResults] | None = None,
    meta: Mapping[str, Any] | None = None,
    print_table: bool = True,
) -> dict[str, Any]:
    """Write every report file for `result` (and baselines on the same frames); return the summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = {method: result, **(baselines or {})}
    summary = {
        "scene": scene,
        "meta": dict(meta or {}),
        "methods": {name: _method_summary(frames) for name, frames in methods.items()},
    }
    (out_dir / "report.json").write_text(json.dumps(summary, indent=2) + "\n")
    _write_csv(out_dir / "per_frame.csv", result, baselines or {})
    write_tum(out_dir / "pred.tum", result.timestamps_ns, result.pred_position, result.pred_orientation)
    write_tum(out_dir / "gt.tum", result.timestamps_ns, result.true_position, result.true_orientation)
    _plot(out_dir / "report.png", result, f"{method} on {scene}", baselines or {})
    table = format_table(summary)
    (out_dir / "table.txt").write_text(table + "\n")
    if print_table:
        LOG.info(table)
    return summary


def _method_summary(frames: FrameResults) -> dict[str, Any]:
    summary = summarize(frames)
    position_err, rotation_err = per_frame_errors(frames)
    summary["per_sequence"] = {
        str(seq): error_summary(position_err[frames.sequence == seq], rotation_err[frames.sequence == seq])
        for seq in dict.fromkeys(frames.sequence.tolist())
    }
    return summary


def _write_csv(path: Path, result: FrameResults, baselines: Mapping[str, FrameResults]) -> None:
    position_err, rotation_err = per_frame_errors(result)
    columns: dict[str, np.ndarray] = {
        "sequence": result.sequence,
        "timestamp_ns": result.timestamps_ns,
    }
    for prefix, p, q in (
        ("true", result.true_position, result.true_orientation),
        ("pred", result.pred_position, result.pred_orientation),
    ):
        columns.update({f"{prefix}_{a}": p[:, i] for i, a in enumerate("xyz")})
        columns.update({f"{prefix}_q{a}": q[:, i] for i, a in enumerate("wxyz")})
    columns["translation_error_m"] = position_err
    columns["rotation_error_deg"] = rotation_err
    if result.true_grid_index is not None:
        columns["true_grid_index"] = result.true_grid_index
        columns["pred_grid_index"] = result.pred_grid_index
        columns["grid_correct"] = (result.true_grid_index == result.pred_grid_index).astype(int)
    columns.update(result.extra)
    for name, frames in baselines.items():
        slug = name.replace(" ", "_")
        columns[f"{slug}_translation_error_m"], columns[f"{slug}_rotation_error_deg"] = per_frame_errors(
            frames
        )
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in zip(*columns.values(), strict=True):
            writer.writerow([f"{v:.6f}" if isinstance(v, float | np.floating) else v for v in row])


def write_tum(path: Path, timestamps_ns: np.ndarray, position: np.ndarray, orientation: np.ndarray) -> None:
    """A TUM trajectory file: `t x y z qx qy qz qw` per line, t in seconds (nanosecond digits)."""
    xyzw = wxyz_to_xyzw(orientation)
    with path.open("w") as handle:
        for ns, p, q in zip(timestamps_ns.tolist(), position, xyzw, strict=True):
            seconds = f"{ns // 10**9}.{ns % 10**9:09d}"
            handle.write(f"{seconds} {' '.join(f'{v:.6f}' for v in (*p, *q))}\n")


def _fold_cell(fold: Mapping[str, Any] | None) -> str:
    """Mean rotation error near the w = 0 fold against the rest, e.g. '4.1° / 3.2° (n=12)'."""
    if not fold or fold.get("mean_ratio") is None:
        return "-"
    near, far = fold["near_mean_rotation_deg"], fold["far_mean_rotation_deg"]
    return f"{near:.1f}° / {far:.1f}° (n={fold['near_frames']})"


def format_table(summary: Mapping[str, Any]) -> str:
    """The paper-format table: median and mean (m, deg), threshold shares, grid accuracy per method.

    A dataset in other units than metres (an SfM capture without a scale source) says so in the title,
    and its positions carry `u` (its units), not `m`.
    """
    scene = summary["scene"]
    units = summary.get("meta", {}).get("dataset", {}).get("units")
    metric = metric_units(units)
    unit = "m" if metric else "u"
    keys = [threshold_name(m, d) for m, d in THRESHOLDS]
    header = ["Method", f"{scene} median", "mean", *[k.replace("_", "/") for k in keys], "grid acc"]
    rows = [header]
    for name, s in summary["methods"].items():
        grid = s["grid_accuracy"]
        rows.append(
            [
                name,
                f"{s['median_position_m']:.3f}{unit}, {s['median_rotation_deg']:.2f}°",
                f"{s['mean_position_m']:.3f}{unit}, {s['mean_rotation_deg']:.2f}°",
                *[f"{100 * s['within'][k]:.1f}%" for k in keys],
                "-" if grid is None else f"{100 * grid:.1f}%",
            ]
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = [" | ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    frames = next(iter(summary["methods"].values()))["frames"]
    folds = [f"{name} {_fold_cell(s.get('near_fold'))}" for name, s in summary["methods"].items()]
    if any(not f.endswith("-") for f in folds):
        lines.append(
            "mean rotation error near the w = 0 fold (|w| < 0.1) / elsewhere (|w| >= 0.3): "
            + "; ".join(folds)
        )
    title = f"{scene}: {frames} frames"
    if not metric:
        title += f"; positions in its units, u ({units}; the thresholds' cm and m read as u)"
    return title + "\n" + "\n".join(lines)


def summarize_uncertainty(result: FrameResults) -> dict[str, Any] | None:
    """The uncertainty part of the summary of `result` (None without uncertainty columns)."""
    position_err, rotation_err = per_frame_errors(result)
    return uncertainty_summary(result.extra, position_err, rotation_err)


def _plot(path: Path, result: FrameResults, title: str, baselines: Mapping[str, FrameResults]) -> None:
    """Trajectory (the method and its first baseline) and per-frame errors (every method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    position_err, rotation_err = per_frame_errors(result)
    spread = np.ptp(result.true_position, axis=0)
    a, b = sorted(np.argsort(spread)[-2:].tolist())
    unsure = summarize_uncertainty(result)
    fig = plt.figure(figsize=(17 if unsure else 12, 5.5), layout="constrained")
    grid = fig.add_gridspec(2, 3 if unsure else 2, width_ratios=(1, 1.3, 1) if unsure else (1, 1.3))
    top = fig.add_subplot(grid[:, 0])
    top.plot(result.true_position[:, a], result.true_position[:, b], "k.-", ms=3, lw=0.6, label="true")
    top.plot(result.pred_position[:, a], result.pred_position[:, b], "r.", ms=3, alpha=0.6, label="predicted")
    for name, frames in list(baselines.items())[:1]:
        top.plot(frames.pred_position[:, a], frames.pred_position[:, b], "b.", ms=2, alpha=0.35, label=name)
    top.set_xlabel(f"{'xyz'[a]} (m)")
    top.set_ylabel(f"{'xyz'[b]} (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(loc="best")
    top.set_title(title)
    frames = np.arange(len(result))
    changes = np.flatnonzero(result.sequence[1:] != result.sequence[:-1]) + 0.5
    for row, (values, label) in enumerate(
        ((position_err, "translation error (m)"), (rotation_err, "rotation error (deg)"))
    ):
        ax = fig.add_subplot(grid[row, 1])
        ax.plot(frames, values, lw=0.8, label="this method")
        ax.axhline(float(np.median(values)), color="gray", ls="--", lw=0.8, label="median")
        for name, other in baselines.items():
            ax.plot(frames, per_frame_errors(other)[row], lw=0.6, alpha=0.6, label=name)
        if baselines:
            ax.set_yscale("log")
        for x in changes:
            ax.axvline(x, color="k", lw=0.5, alpha=0.4)
        ax.set_ylabel(label)
        ax.legend(loc="upper right")
    ax.set_xlabel("frame (vertical lines: sequence changes)")
    if unsure:
        keep = 100 * np.asarray(unsure["sparsification_keep"])
        for row, (key, label, err) in enumerate(
            (
                ("sparsification_position_m", "median translation error (m)", position_err),
                ("sparsification_rotation_deg", "median rotation error (deg)", rotation_err),
            )
        ):
            ax = fig.add_subplot(grid[row, 2])
            ax.plot(keep, unsure[key], "o-", label="most confident first")
            oracle = [float(np.median(np.sort(err)[: max(1, round(k / 100 * len(err)))])) for k in keep]
            ax.plot(keep, oracle, "k:", label="oracle (by true error)")
            ax.invert_xaxis()
            ax.set_ylabel(label)
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlabel("frames kept (%), sparsification")
    fig.savefig(path, dpi=100)
    plt.close(fig)
