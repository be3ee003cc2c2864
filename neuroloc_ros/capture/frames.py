"""The capture's images: every Nth image of a folder, frame of a video, or message of a bag's topic.

Each source writes (or copies) its chosen images into one folder under names that sort in capture
order, and returns them as `Shot`s: the file name and, for a bag, the image's header stamp (which
the scale stage matches to a pose topic).
"""

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from neuroloc_ros import bags
from neuroloc_ros.errors import NeuroLocError

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "Shot", "folder_images", "read_shots", "source_kind"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
BAG_SUFFIXES = (".mcap", ".db3")


class Shot(NamedTuple):
    """One image of the capture: its file name in the images folder, its stamp (bags only)."""

    name: str
    stamp_ns: int | None = None


def source_kind(source: Path) -> str:
    """The kind of `source`: "folder", "video" or "bag"; one line when it is none of them."""
    if not source.exists():
        raise NeuroLocError(f"{source}: not found")
    if source.is_dir():
        if (source / "metadata.yaml").is_file() or any(source.glob("*.mcap")) or any(source.glob("*.db3")):
            return "bag"
        return "folder"
    if source.suffix.lower() in BAG_SUFFIXES:
        return "bag"
    if source.suffix.lower() in VIDEO_SUFFIXES:
        return "video"
    raise NeuroLocError(
        f"{source}: not a folder of images, a video ({', '.join(VIDEO_SUFFIXES)}) or a ROS 2 bag"
    )


def folder_images(folder: Path) -> list[Path]:
    """The images of a folder and its sub-folders, sorted by their path below it."""
    files = sorted(
        (p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
        key=lambda p: p.relative_to(folder).as_posix(),
    )
    if not files:
        raise NeuroLocError(f"{folder}: no {', '.join(IMAGE_SUFFIXES)} images")
    return files


def _write_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise NeuroLocError(f"{path}: cannot write the image")


def _from_folder(folder: Path, out: Path, every: int) -> Iterator[Shot]:
    chosen = folder_images(folder)[::every]
    for path in tqdm(chosen, desc="frames", unit="image", leave=False):
        name = path.relative_to(folder).as_posix()
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, out / name)
        yield Shot(name)


def _from_video(video: Path, out: Path, every: int) -> Iterator[Shot]:
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise NeuroLocError(f"{video}: OpenCV cannot open this video")
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    try:
        with tqdm(total=total, desc="frames", unit="frame", leave=False) as bar:
            index = 0
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                bar.update(1)
                if index % every == 0:
                    name = f"frame-{index:06d}.png"
                    if not cv2.imwrite(str(out / name), bgr):
                        raise NeuroLocError(f"{out / name}: cannot write the image")
                    yield Shot(name)
                index += 1
    finally:
        capture.release()


def _from_bag(bag: Path, out: Path, every: int, topic: str) -> Iterator[Shot]:
    bags.topic_type(bag, topic, bags.IMAGE_TYPES)
    total = bags.message_counts(bag).get(topic)
    messages = bags.iter_messages(bag, topic)
    for index, (_, msg) in enumerate(tqdm(messages, total=total, desc="frames", unit="msg", leave=False)):
        if index % every:
            continue
        name = f"frame-{index:06d}.png"
        _write_png(out / name, bags.rgb_of(msg))
        yield Shot(name, bags.stamp_ns(msg))


def read_shots(source: Path, out: Path, *, every: int = 1, image_topic: str = bags.IMAGE_TOPIC) -> list[Shot]:
    """Every `every`-th image of `source` (folder, video or bag) written into `out`, in capture order."""
    if every < 1:
        raise NeuroLocError(f"{source}: --every must be at least 1, got {every}")
    out.mkdir(parents=True, exist_ok=True)
    kind = source_kind(source)
    if kind == "folder":
        return list(_from_folder(source, out, every))
    if kind == "video":
        shots = list(_from_video(source, out, every))
        if not shots:
            raise NeuroLocError(f"{source}: OpenCV read no frame from this video")
        return shots
    shots = list(_from_bag(source, out, every, image_topic))
    if not shots:
        raise NeuroLocError(f"{source}: no message on {image_topic}")
    return shots
