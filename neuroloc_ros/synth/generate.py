"""One synthetic dataset: scene, lighting and paths from the seed, rendered into the 7-Scenes layout.

Random streams are split from the seed per purpose (scene, lighting, one per sequence), so the
scene does not depend on --frames or the number of sequences. The same config gives the same
bytes. Sequences 1..train are the training split, the following ones the test split.
"""

import json
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from neuroloc_ros import bags
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.synth.render import Renderer, default_intrinsics
from neuroloc_ros.synth.scene import Lighting, Scene, SceneOptions, build_scene, sequence_lighting
from neuroloc_ros.synth.trajectory import camera_path
from neuroloc_ros.synth.writer import sequence_dir, write_frame, write_splits

METADATA = "synth.json"


@dataclass(frozen=True)
class BagOptions:
    """Which sequences also go into a ROS 2 bag (OUT/bags/seq-XX), and how."""

    sequences: tuple[int, ...]
    storage: str = "mcap"
    image: str = "compressed"
    image_topic: str = bags.IMAGE_TOPIC


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines the output."""

    seed: int = 0
    frames: int = 300
    width: int = 640
    height: int = 480
    train_sequences: int = 2
    test_sequences: int = 1
    lighting_change: bool = False
    fps: float = 10.0
    scene: SceneOptions = field(default_factory=SceneOptions)
    bag: BagOptions | None = None

    @property
    def train(self) -> list[int]:
        """Sequence numbers of the training split."""
        return list(range(1, self.train_sequences + 1))

    @property
    def test(self) -> list[int]:
        """Sequence numbers of the test split."""
        return list(range(self.train_sequences + 1, self.train_sequences + self.test_sequences + 1))


def check_config(config: SynthConfig, out: Path) -> None:
    """Refuse what cannot be written: a used output folder, empty sizes, unknown bag sequences."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise NeuroLocError(f"{out}: exists and is not an empty folder (choose a new one)")
    if config.frames < 1 or config.width < 8 or config.height < 8:
        raise NeuroLocError(f"{out}: need at least 1 frame and 8 x 8 pixels")
    if config.train_sequences < 1 or config.test_sequences < 1:
        raise NeuroLocError(f"{out}: need at least one training and one test sequence")
    if config.fps <= 0:
        raise NeuroLocError(f"{out}: --fps must be positive")
    if config.scene.photo_texture and (config.scene.repeated_texture or config.scene.textureless):
        raise NeuroLocError(f"{out}: --photo-texture would break --repeated-texture and --textureless")
    if config.bag is not None:
        known = set(config.train + config.test)
        unknown = sorted(set(config.bag.sequences) - known)
        if unknown:
            raise NeuroLocError(f"{out}: --bag-sequences {unknown} not among the sequences {sorted(known)}")


@dataclass
class Plan:
    """What a config renders: the scene, its renderer, and a light and a path per sequence."""

    scene: Scene
    renderer: Renderer
    lighting: list[Lighting]
    paths: list[tuple[NDArray, NDArray]]  # (positions (N, 3), camera-to-world rotations (N, 3, 3))


def plan(config: SynthConfig) -> Plan:
    """Scene, lighting and camera paths of a config, each from its own stream of the seed."""
    scene_seq, light_seq, path_seq = np.random.SeedSequence(config.seed).spawn(3)
    scene = build_scene(np.random.default_rng(scene_seq), config.scene)
    count = config.train_sequences + config.test_sequences
    lighting = sequence_lighting(np.random.default_rng(light_seq), scene, count, config.lighting_change)
    paths = [camera_path(np.random.default_rng(s), scene, config.frames) for s in path_seq.spawn(count)]
    renderer = Renderer(scene, default_intrinsics(config.width, config.height), config.width, config.height)
    return Plan(scene, renderer, lighting, paths)


def generate(config: SynthConfig, out: Path, progress: bool = True) -> dict:
    """Render and write the dataset under `out`; returns the metadata written to synth.json."""
    check_config(config, out)
    planned = plan(config)
    scene, renderer, lighting, paths = planned.scene, planned.renderer, planned.lighting, planned.paths
    numbers = config.train + config.test
    K = renderer.K

    if config.bag is not None:
        from neuroloc_ros.synth.bag import SequenceBag, bag_description  # rosbags only when asked for

    out.mkdir(parents=True, exist_ok=True)
    bars = tqdm(total=config.frames * len(numbers), desc="synth", unit="frame", disable=not progress)
    for number, light, (positions, rotations) in zip(numbers, lighting, paths, strict=True):
        directory = sequence_dir(out, number)
        directory.mkdir()
        with ExitStack() as stack:
            bag = None
            if config.bag is not None and number in config.bag.sequences:
                (out / "bags").mkdir(exist_ok=True)
                bag = stack.enter_context(
                    SequenceBag(
                        out / "bags" / directory.name,
                        K,
                        config.fps,
                        storage=config.bag.storage,
                        image=config.bag.image,
                        image_topic=config.bag.image_topic,
                    )
                )
            for index, (position, rotation) in enumerate(zip(positions, rotations, strict=True)):
                rgb = renderer.render(rotation, position, light)
                write_frame(directory, index, rgb, rotation, position)
                if bag is not None:
                    bag.add(index, rgb, rotation, position)
                bars.update()
    bars.close()
    write_splits(out, config.train, config.test)
    metadata = {
        "generator": "neuroloc synth",
        "config": asdict(config),
        "width": config.width,
        "height": config.height,
        "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "K": K.tolist()},
        "camera_axes": "OpenCV optical: x right, y down, z forward; pose files are camera-to-world",
        "world_axes": "z up, metres; the room spans [0, size_m]",
        "fps": config.fps,
        "splits": {"train": config.train, "test": config.test},
        "lighting": {
            sequence_dir(out, n).name: asdict(light) for n, light in zip(numbers, lighting, strict=True)
        },
        "scene": scene.describe(),
    }
    if config.bag is not None:
        description = bag_description(config.bag.image, config.bag.image_topic, config.bag.storage)
        metadata["bags"] = {f"bags/{sequence_dir(out, n).name}": description for n in config.bag.sequences}
    (out / METADATA).write_text(json.dumps(metadata, indent=2) + "\n")
    return metadata
