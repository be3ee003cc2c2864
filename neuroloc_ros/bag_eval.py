"""`neuroloc bag-eval BAG --model M`: evaluate an exported model on a ROS 2 bag, offline.

The bag is streamed (images are decoded with `bags.rgb_of` and run through the model in
batches of equal size, so memory does not grow with the bag); ground truth, which is small, is
read first and matched on header stamps with the bag dataset's `match_poses`. Outputs, in --out:
the report of `neuroloc eval` (`evaluation.report.write_report`) and `predictions/`, a new mcap
bag with the predictions as PoseStamped on /neuroloc/pose (source image stamps, frame `map`)
and the ground truth as recorded, for `evo_ape bag2` and Foxglove. A bag that breaks part-way
still gets the report of the frames read before the damage, then the error.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from queue import Empty, Queue
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from neuroloc_ros import bags
from neuroloc_ros.bag_scoring import (
    PREDICTION_BAG,
    PredictionBag,
    Predictions,
    RefinementRows,
    add_bag_arguments,
    bag_camera,
    gate_settings,
    resolve_ground_truth,
    write_outputs,
)
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.node.gating import GateSettings
from neuroloc_ros.sitemap.pipeline import (
    RefinedLocalizer,
    refinement_columns,
    refinement_summary,
    resolve_map_path,
)

T = TypeVar("T")


@dataclass
class Batch:
    """Consecutive images of one size: bag times, header stamps and the RGB stack (B, H, W, 3)."""

    bag_times_ns: list[int]
    stamps_ns: list[int]
    rgb: NDArray[np.uint8]


class ImageStream:
    """A bag's image topic as batches of up to `batch_size` consecutive images of equal size.

    Reading stops at a corrupt or truncated part of the bag: the images before it are still
    yielded and the error is kept in `damage`. Damage before the first image is raised.
    """

    def __init__(
        self,
        bag: Path,
        topic: str,
        batch_size: int,
        adapt: Callable[[NDArray[np.uint8]], NDArray[np.uint8]] | None = None,
    ) -> None:
        self.bag, self.topic, self.batch_size, self.adapt = bag, topic, batch_size, adapt
        self.damage: str | None = None
        self.images = 0

    def __iter__(self) -> Iterator[Batch]:
        times: list[int] = []
        stamps: list[int] = []
        images: list[NDArray[np.uint8]] = []
        try:
            for bag_time, msg in bags.iter_messages(self.bag, self.topic):
                try:
                    rgb = bags.rgb_of(msg)
                except NeuroLocError as exc:
                    raise NeuroLocError(
                        f"{self.bag}: {self.topic}: the model takes RGB images; {exc}"
                    ) from None
                if self.adapt is not None:
                    rgb = self.adapt(rgb)
                if images and (rgb.shape != images[0].shape or len(images) == self.batch_size):
                    yield Batch(times, stamps, np.stack(images))
                    times, stamps, images = [], [], []
                times.append(bag_time)
                stamps.append(bags.stamp_ns(msg))
                images.append(rgb)
                self.images += 1
        except NeuroLocError as exc:
            if not self.images:
                raise
            self.damage = str(exc)
        if images:
            yield Batch(times, stamps, np.stack(images))


def prefetch(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """The items of `items`, produced by a background thread up to `depth` ahead.

    Reading and decoding the next batch overlaps with inference on this one (both release the
    GIL). An exception in the producer is raised here, after the items before it.
    """
    queue: Queue[tuple[bool, Any]] = Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                queue.put((True, item))
        except BaseException as exc:  # handed to the consumer, which re-raises it
            queue.put((False, exc))
            return
        queue.put((False, None))

    thread = threading.Thread(target=produce, name="bag-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            ok, item = queue.get()
            if not ok:
                if item is not None:
                    raise item
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():
            with suppress(Empty):
                queue.get(timeout=0.05)


@dataclass
class BagEvalResult:
    """What `bag_eval` did: the summary (None without metrics), counts, throughput and damage."""

    summary: dict[str, Any] | None
    frames: int
    seconds: float
    prediction_bag: Path
    damage: str | None


def bag_eval(
    bag: Path,
    model: Path,
    image_topic: str,
    gt_topic: str | None,
    out: Path,
    *,
    batch_size: int = 16,
    max_gap_ms: float = 50.0,
    device: str = "cpu",
    gate: GateSettings | None = None,
    site_map: str | Path = "none",
    progress: bool = True,
    print_table: bool = True,
    precision: str = "auto",
) -> BagEvalResult:
    """Stream the bag through the model; write the report and the prediction bag into `out`.

    The predictions are also passed through the node's gate (`gate`, default GateSettings()) in
    stamp order, and the report gives the accuracy before and after it. With a `site_map`
    ('auto': the model's map beside it, if there) every image is refined against it, one at a time
    as the node does; NeuroLoc alone and retrieval over the map's keyframes become rows beside it.
    """
    from tqdm import tqdm

    from neuroloc_ros.modelfile.localizer import (
        Localizer,
        NonFiniteOutputError,
        Prediction,
        uncertainty_columns,
    )

    if batch_size < 1:
        raise NeuroLocError(f"--batch-size {batch_size} must be at least 1")
    bag = Path(bag)
    image_type = bags.topic_type(bag, image_topic, bags.IMAGE_TYPES)
    gt, skip_reason = resolve_ground_truth(bag, gt_topic)
    gate = gate or GateSettings()
    localizer = Localizer(model, device=device, precision=precision)
    localizer.set_online_memory(False)
    grid = localizer.grid
    total = bags.message_counts(bag).get(image_topic) or None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer = PredictionBag(out / PREDICTION_BAG, gt, bags.bag_topics(bag)[gt.topic] if gt else None)
    predictions = Predictions()
    uncertainty: dict[str, list[float]] = {}
    bar = tqdm(total=total, desc="bag-eval", unit="img", file=sys.stderr, disable=not progress)
    started = time.perf_counter()
    camera = bag_camera(bag, image_topic, localizer.camera)
    map_path = resolve_map_path(site_map, Path(model))
    refined = None if map_path is None else RefinedLocalizer(localizer, map_path)
    rows: RefinementRows | None = None if refined is None else RefinementRows(grid)
    stream = ImageStream(bag, image_topic, 1 if refined else batch_size, None if refined else camera.adapt)

    def run(batch: Batch) -> Prediction:
        """The batch's published predictions: the model's, or (one image) the refined frame's."""
        if refined is None or rows is None:
            return localizer.predict(batch.rgb)
        rgb = batch.rgb[0]
        located = refined.locate(rgb, camera.contract.live, camera.adapt(rgb))
        rows.add(batch.bag_times_ns[0], batch.stamps_ns[0], located)
        return located.published

    try:
        for batch in prefetch(stream):
            try:
                pred = run(batch)
            except NonFiniteOutputError as exc:
                stamp = batch.stamps_ns[exc.frames[0]]
                raise NeuroLocError(
                    f"{model}: non-finite pose for the image stamped {stamp} ns; refusing to report"
                ) from None
            for key, values in uncertainty_columns(pred).items():
                uncertainty.setdefault(key, []).extend(values.tolist())
            for i, (bag_time, stamp) in enumerate(zip(batch.bag_times_ns, batch.stamps_ns, strict=True)):
                position, orientation = pred.position[i], pred.orientation_wxyz[i]
                predictions.add(bag_time, stamp, position, orientation, pred.grid_index[i])
                writer.write(bag_time, stamp, position, orientation)
            bar.update(len(batch.stamps_ns))
    finally:
        seconds = time.perf_counter() - started
        bar.close()
        writer.close()
        if refined is not None:
            refined.close()
    damage = stream.damage
    if not predictions and damage is None:
        raise NeuroLocError(f"{bag}: the image topic {image_topic} has no messages")
    meta = {
        **localizer.report_meta(),
        "bag": str(bag),
        "image_topic": image_topic,
        "image_type": image_type,
        "gt_topic": gt.topic if gt else None,
        "images": len(predictions),
        "frames_per_second": len(predictions) / seconds if seconds > 0 else None,
        "prediction_bag": str(writer.path),
        "damage": damage,
        "camera": camera.status(),
    }
    if refined is not None and rows is not None:
        meta["site_map"] = {"path": str(refined.map_path), **refined.site_map.describe()}
        meta["refinement"] = refinement_summary(rows.results)
        uncertainty.update({k: v.tolist() for k, v in refinement_columns(rows.results).items()})
    summary = write_outputs(
        out,
        predictions,
        gt,
        skip_reason,
        grid=grid,
        scene=bag.name,
        method=f"NeuroLoc ({meta['variant']})" + (" + site map" if refined else ""),
        meta=meta,
        max_gap_ns=round(max_gap_ms * 1e6),
        print_table=print_table,
        extra={k: np.asarray(v) for k, v in uncertainty.items()},
        gating=(gate, predictions.gate(gate, uncertainty.get("confidence"))),
        baselines=None if rows is None else rows.baselines(),
    )
    return BagEvalResult(summary, len(predictions), seconds, writer.path, damage)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc bag-eval`."""
    parser = subparsers.add_parser(
        "bag-eval",
        help="evaluate a model on a ROS 2 bag offline (report + prediction bag)",
        description="Stream a bag's images through an exported model in batches, match ground truth on "
        "header stamps, write the report of `neuroloc eval` (report.json, per_frame.csv, pred.tum, "
        "gt.tum, report.png, table.txt) and predictions/ (mcap: /neuroloc/pose + the ground truth).",
    )
    add_bag_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("out/bag_eval"), help="report folder (%(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, metavar="N", help="%(default)s")
    parser.add_argument("--device", default="cpu", help="torch device (%(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_bag_eval)


def _cmd_bag_eval(args: argparse.Namespace) -> int:
    result = bag_eval(
        args.bag,
        args.model,
        args.image_topic,
        args.gt_topic,
        args.out,
        batch_size=args.batch_size,
        max_gap_ms=args.max_gap_ms,
        device=args.device,
        gate=gate_settings(args),
        site_map=args.map,
        progress=not args.quiet,
        precision=args.precision,
    )
    rate = result.frames / result.seconds if result.seconds > 0 else float("nan")
    print(f"{result.frames} images in {result.seconds:.1f} s ({rate:.1f} img/s); outputs in {args.out}")
    if result.damage:
        raise NeuroLocError(f"{result.damage}; report of the {result.frames} images before it in {args.out}")
    return 0
