"""The ranked ablation (README "Accuracy check"): every variant x seed, trained, exported, evaluated.

    python tools/ablation.py out/ablation [--config config/ablation/base.yaml] [--seeds 0 1 2]
                             [--jobs 2] [--variants posenet base hebbian neuroloc]

Renders the demo scene (seed 5, 4 training passes, 1 test pass, 160x120) into OUT/scene, then per
(variant, seed): `neuroloc train` (one thread, `--jobs` runs at a time), `neuroloc export` of
best.pt (chosen on the held-out tail of the training passes, never on the test pass), `neuroloc
eval` on the test pass (with the baselines) and on the training frames. A run whose files exist is
not repeated, so the script resumes where it stopped. Finally OUT/ablation.json, OUT/ablation.csv,
OUT/table.md and OUT/ablation.png: mean +- std over seeds of the median position, median rotation
and the 50 cm / 5 deg share, test and training frames, beside mean pose and retrieval.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

VARIANTS = ("posenet", "base", "hebbian", "neuroloc")
SCENE = ["--seed", "5", "--frames", "150", "--size", "160x120", "--train-sequences", "4"]
METRICS = ("median_position_m", "median_rotation_deg", "within_50cm_5deg")


def neuroloc(*args: str, log: Path | None = None, threads: int | None = None) -> None:
    """Run one `neuroloc` command; its output goes to `log` when given."""
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    command = [sys.executable, "-m", "neuroloc_ros.cli", *args]
    if log is None:
        subprocess.run(command, check=True, env=env)
        return
    with log.open("w") as handle:
        subprocess.run(command, check=True, env=env, stdout=handle, stderr=subprocess.STDOUT)


def run_one(out: Path, config: Path, variant: str, seed: int) -> dict[str, object]:
    """Train, export and evaluate one (variant, seed); returns its figures and training time."""
    run = out / f"{variant}-{seed}"
    scene = out / "scene"
    run.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    if not (run / "train.done").is_file():
        resume = ["--resume"] if (run / "last.pt").is_file() else []
        args = ["train", "7scenes", str(scene), "--variant", variant, "--seed", str(seed), "--out", str(run)]
        neuroloc(*args, *(resume or ["--config", str(config)]), "--quiet", log=run / "train.log", threads=1)
        (run / "train.done").write_text(f"{time.perf_counter() - started:.0f}\n")
    model = run / "model.pt"
    if not model.is_file():
        neuroloc("export", str(run / "best.pt"), "-o", str(model), log=run / "export.log")
    for split, extra in (("test", ["--baselines"]), ("train", [])):
        if not (run / split / "report.json").is_file():
            neuroloc(
                "eval", str(model), "7scenes", str(scene), "--split", split, *extra, "--quiet",
                "--out", str(run / split), log=run / f"eval-{split}.log",
            )  # fmt: skip
    print(f"done {variant} seed {seed}", flush=True)
    return {"variant": variant, "seed": seed, "train_s": float((run / "train.done").read_text())}


def figures(summary: dict[str, object]) -> dict[str, float]:
    """The three ranked figures of one method's summary."""
    within = summary["within"]
    assert isinstance(within, dict)
    return {
        "median_position_m": float(summary["median_position_m"]),
        "median_rotation_deg": float(summary["median_rotation_deg"]),
        "within_50cm_5deg": float(within["50cm_5deg"]),
    }


def method(report: Path, name: str | None = None) -> dict[str, object]:
    """The summary of the model (name None) or of a baseline in a report.json."""
    methods = json.loads(report.read_text())["methods"]
    key = name if name is not None else next(k for k in methods if k.startswith("NeuroLoc"))
    return methods[key]


def aggregate(out: Path, variants: list[str], seeds: list[int]) -> list[dict[str, object]]:
    """Rows of the table: per variant mean and std over seeds, then the baselines."""
    rows = []
    for variant in variants:
        test = [figures(method(out / f"{variant}-{s}" / "test" / "report.json")) for s in seeds]
        train = [figures(method(out / f"{variant}-{s}" / "train" / "report.json")) for s in seeds]
        times = [float((out / f"{variant}-{s}" / "train.done").read_text()) for s in seeds]
        row: dict[str, object] = {
            "method": variant,
            "seeds": len(seeds),
            "train_s_mean": float(np.mean(times)),
        }
        for where, values in (("test", test), ("train", train)):
            for k in METRICS:
                column = [v[k] for v in values]
                row[f"{where}_{k}_mean"] = float(np.mean(column))
                row[f"{where}_{k}_std"] = float(np.std(column))
        rows.append(row)
    first = out / f"{variants[0]}-{seeds[0]}" / "test" / "report.json"
    for name in ("mean pose", "retrieval"):
        base = figures(method(first, name))
        rows.append({"method": name, **{f"test_{k}_mean": v for k, v in base.items()}})
    return rows


def table(rows: list[dict[str, object]]) -> str:
    """Markdown table of the rows."""

    def cell(row: dict[str, object], where: str, key: str, scale: float, digits: int) -> str:
        mean = row.get(f"{where}_{key}_mean")
        if mean is None:
            return "–"
        std = row.get(f"{where}_{key}_std")
        text = f"{float(mean) * scale:.{digits}f}"
        return text if std is None else f"{text} ± {float(std) * scale:.{digits}f}"

    lines = [
        "| method | test median m | test median ° | test 50 cm/5° % | train median m | train median ° "
        "| train 50 cm/5° % |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        parts = [str(row["method"])]
        for where in ("test", "train"):
            parts += [
                cell(row, where, "median_position_m", 1.0, 3),
                cell(row, where, "median_rotation_deg", 1.0, 2),
                cell(row, where, "within_50cm_5deg", 100.0, 1),
            ]
        lines.append("| " + " | ".join(parts) + " |")
    return "\n".join(lines)


def plot(rows: list[dict[str, object]], path: Path) -> None:
    """Bars with std whiskers: the three figures on the test pass, baselines as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = [r for r in rows if "test_median_position_m_std" in r]
    baselines = [r for r in rows if r not in models]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), layout="constrained")
    for ax, key, label in zip(
        axes,
        METRICS,
        ("median position error (m)", "median rotation error (deg)", "within 50 cm / 5 deg"),
        strict=True,
    ):
        x = np.arange(len(models))
        for offset, where in ((-0.2, "test"), (0.2, "train")):
            ax.bar(
                x + offset, [r[f"{where}_{key}_mean"] for r in models], 0.4,
                yerr=[r[f"{where}_{key}_std"] for r in models], capsize=3, label=f"{where} frames",
            )  # fmt: skip
        for i, base in enumerate(baselines):
            ax.axhline(float(base[f"test_{key}_mean"]), color=f"C{i + 3}", ls="--", label=str(base["method"]))
        ax.set_xticks(x, [str(r["method"]) for r in models])
        ax.set_title(label)
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    """Render, run every (variant, seed), write the table."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("out", type=Path)
    parser.add_argument("--config", type=Path, default=Path("config/ablation/base.yaml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time, one thread each (%(default)s)")
    args = parser.parse_args()
    scene = args.out / "scene"
    if not (scene / "synth.json").is_file():
        neuroloc("synth", str(scene), *SCENE)
    runs = [(v, s) for s in args.seeds for v in args.variants]
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {vs: pool.submit(run_one, args.out, args.config, *vs) for vs in runs}
    failed = [f"{v} seed {s}: {f.exception()}" for (v, s), f in futures.items() if f.exception()]
    if failed:
        sys.exit("ablation: runs failed (their logs are in OUT/VARIANT-SEED/):\n" + "\n".join(failed))
    rows = aggregate(args.out, args.variants, args.seeds)
    (args.out / "ablation.json").write_text(json.dumps(rows, indent=2))
    with (args.out / "ablation.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    text = table(rows)
    (args.out / "table.md").write_text(text + "\n")
    plot(rows, args.out / "ablation.png")
    print(text)


if __name__ == "__main__":
    main()
