"""Shared fixtures: ROS isolation (own domain, loopback discovery) and small real artefacts."""

import fcntl
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The real samples (../shared/data/README.md): one setting, NEUROLOC_SAMPLE_DATA, defaulting to the
# folder beside the checkout. Absent at the default: their tests skip. Set to a missing or wrong folder,
# or absent with NEUROLOC_REQUIRE_SAMPLES=1 (.ci/run): the run stops with one line saying so.
SAMPLE_DATA_VAR = "NEUROLOC_SAMPLE_DATA"
REQUIRE_SAMPLES_VAR = "NEUROLOC_REQUIRE_SAMPLES"
DEFAULT_SAMPLE_DATA = ROOT.parent / "shared" / "data"
SAMPLES = ("7scenes-sample/stairs", "robotcar-loop")
DOMAIN_LOCKS = Path("/tmp/neuroloc_ros_domains")

ROS_FIXTURES = frozenset({"ros_domain", "ros_domain_module"})
SLOW_FIXTURES = frozenset({"built"})  # a map build


# The modules by their time, longest first (the sum of their tests' --durations on a 2-core EPYC,
# this release, a fresh clone; the rest take under 4 s). pytest-xdist (`--no-loadscope-reorder`, the
# Makefile) hands whole modules out in this order to whichever worker is free: a long one handed out
# last would keep one worker busy while the other idles.
LONGEST_FIRST = (
    "test_capture.py",  # 84 s (more with ../shared: the llff sample)
    "test_hostile_round4.py",  # 73 s
    "test_node.py",  # 66 s
    "test_node_safety.py",  # 55 s
    "test_hostile_round3.py",  # 53 s
    "test_map_scale.py",  # 52 s
    "test_onnx.py",  # 50 s
    "test_bench_model.py",  # 44 s
    "test_export.py",  # 41 s
    "test_replay.py",  # 38 s
    "test_modelfile_hostile.py",  # 24 s
    "test_sitemap.py",  # 22 s
    "test_live_rate.py",  # 22 s
    "test_storage_stability.py",  # 19 s
    "test_node_refine.py",  # 18 s
    "test_bench_soak.py",  # 18 s
    "test_camera_contract.py",  # 18 s
    "test_cli_errors.py",  # 17 s
    "test_raw_transport.py",  # 16 s
    "test_export_frozen.py",  # 14 s
    "test_ddp.py",  # 13 s
    "test_architecture.py",  # 12 s
    "test_quantize.py",  # 12 s
    "test_synth.py",  # 12 s
    "test_bag_eval.py",  # 10 s
    "test_train.py",  # 10 s
    "test_precision.py",  # 9 s
    "test_hebbian.py",  # 8 s
    "test_colcon.py",  # 8 s
    "test_onednn.py",  # 7 s
    "test_bench_bag.py",  # 5 s
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test that starts ROS (it claims a domain) as `ros` and every test on a built map as
    `slow`, which `make test-fast` skips; the longest modules first, the others in their order."""
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        if ROS_FIXTURES & fixtures:
            item.add_marker(pytest.mark.ros)
        if SLOW_FIXTURES & fixtures:
            item.add_marker(pytest.mark.slow)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def _sample_data_problem() -> tuple[Path, str | None]:
    """The sample folder this run uses, and what is wrong with it (None when every sample is there)."""
    folder = Path(os.environ.get(SAMPLE_DATA_VAR) or DEFAULT_SAMPLE_DATA).resolve()
    if not folder.is_dir():
        return folder, f"real sample data not found: no folder {folder}"
    missing = [name for name in SAMPLES if not (folder / name).is_dir()]
    if missing:
        return folder, f"real sample data incomplete: {folder} has no {', '.join(missing)}"
    return folder, None


def pytest_configure(config: pytest.Config) -> None:
    """A sample folder named explicitly (or required) must hold the samples: else one usage error."""
    del config
    _, problem = _sample_data_problem()
    if problem and (os.environ.get(SAMPLE_DATA_VAR) or os.environ.get(REQUIRE_SAMPLES_VAR) == "1"):
        why = f"{SAMPLE_DATA_VAR} is set" if os.environ.get(SAMPLE_DATA_VAR) else f"{REQUIRE_SAMPLES_VAR}=1"
        raise pytest.UsageError(f"{problem} ({why}; see ../shared/data/README.md)")


@pytest.fixture(scope="session")
def sample_data() -> Path:
    """The folder of real samples (7scenes-sample/, robotcar-loop/); the test skips when it is absent."""
    folder, problem = _sample_data_problem()
    if problem:
        pytest.skip(f"{problem} (set {SAMPLE_DATA_VAR} to the folder described in ../shared/data/README.md)")
    return folder


# Every process a test starts inherits loopback-only discovery.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# A pytest-xdist worker beside others, and every process its tests start, run torch on one thread
# unless the caller set a count: two workers' processes of two threads each on two cores compete for
# them (the whole suite: 12 min 43 s of CPU against 15 min 47 s). A set OMP_NUM_THREADS turns the
# Localizer's thread probe off; the tests of the probe unset it (`probing_threads`).
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def probing_threads() -> Iterator[None]:
    """OMP_NUM_THREADS unset while the module runs: the processes it starts probe their threads."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        yield


def _claim_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Claim a free domain with a file lock, export it, release it when the generator ends."""
    DOMAIN_LOCKS.mkdir(exist_ok=True)
    for domain in range(1, 101):
        handle = (DOMAIN_LOCKS / f"{domain}.lock").open("w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        try:
            yield domain
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    pytest.fail("no free ROS domain id in 1..100")


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A ROS_DOMAIN_ID no other test on this machine holds, exported to child processes.

    Domains are claimed with a file lock, so concurrent pytest sessions never share one.
    """
    yield from _claim_domain(monkeypatch)


@pytest.fixture(scope="module")
def ros_domain_module() -> Iterator[int]:
    """Like `ros_domain`, held for a whole test module (one node process serving many tests)."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        yield from _claim_domain(monkeypatch)


def made_once(tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], object]) -> Path:
    """The folder `name`, filled by `make(folder)` once per run: by the first pytest-xdist worker that
    asks (under a file lock), read as it is by the others. Tests only read what is in it."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's folder, above every worker's own
    folder = root / f"once-{name}"
    with (root / f"once-{name}.lock").open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        if not (folder / ".made").exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            make(folder)
            (folder / ".made").touch()
    return folder


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained exported model (neuroloc, resnet18, D = 64, 64 x 64 input), made once per run."""
    from neuroloc_ros.modelfile.build import export_untrained

    def make(folder: Path) -> None:
        export_untrained(
            folder / "tiny.pt", variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=64
        )

    return made_once(tmp_path_factory, "tiny_model", make) / "tiny.pt"


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic 7-Scenes layout (seed 3, 12 frames per sequence, 80 x 60), made once per run."""
    from neuroloc_ros.synth.generate import SynthConfig, generate

    def make(folder: Path) -> None:
        generate(SynthConfig(seed=3, frames=12, width=80, height=60), folder / "scene", progress=False)

    return made_once(tmp_path_factory, "synth_scene", make) / "scene"


@pytest.fixture(scope="session")
def damaged_models(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """tiny_model saved again, damaged: "flipped" (one weight changed, the metadata's sha256 left as
    it was), "nan" (a NaN bias, the sha256 updated to match), "no_input_size" (metadata without
    input_size) and "linear" (a scripted nn.Linear carrying tiny_model's metadata)."""
    import json

    import torch

    from neuroloc_ros.modelfile.contract import METADATA_FILE, seal_metadata, weights_sha256
    from neuroloc_ros.modelfile.reader import read_metadata

    def make(folder: Path) -> None:
        for name, fix_sha in (("flipped", False), ("nan", True)):
            module = torch.jit.load(str(tiny_model))
            with torch.no_grad():
                if name == "flipped":
                    module.net.position.weight[0, 0] += 1.0
                else:
                    module.net.position.bias.fill_(float("nan"))
            metadata = read_metadata(tiny_model)
            if fix_sha:
                metadata["weights_sha256"] = weights_sha256(module.net)
            torch.jit.save(
                module, str(folder / f"{name}.pt"), _extra_files={METADATA_FILE: seal_metadata(metadata)}
            )
        metadata = read_metadata(tiny_model)
        linear = torch.jit.script(torch.nn.Linear(3, 3))
        torch.jit.save(linear, str(folder / "linear.pt"), _extra_files={METADATA_FILE: json.dumps(metadata)})
        del metadata["input_size"]
        module = torch.jit.load(str(tiny_model))
        torch.jit.save(
            module, str(folder / "no_input_size.pt"), _extra_files={METADATA_FILE: seal_metadata(metadata)}
        )

    folder = made_once(tmp_path_factory, "damaged", make)
    return {name: folder / f"{name}.pt" for name in ("flipped", "nan", "linear", "no_input_size")}


@pytest.fixture(scope="session")
def map_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered room at 320 x 240: two training sequences and one test sequence of 40 frames."""
    from neuroloc_ros.synth.generate import SynthConfig, generate

    def make(folder: Path) -> None:
        generate(SynthConfig(seed=4, frames=40, width=320, height=240), folder / "scene", progress=False)

    return made_once(tmp_path_factory, "sitemap", make) / "scene"


@pytest.fixture(scope="session")
def built(map_scene: Path, tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """`neuroloc map build` of map_scene's training split for tiny_model: (map path, its output)."""

    def make(folder: Path) -> None:
        command = [sys.executable, "-m", "neuroloc_ros.cli", "map", "build", "7scenes", str(map_scene)]
        command += [
            "--model",
            str(tiny_model),
            "-o",
            str(folder / "scene.map"),
            "--quiet",
            "--feature",
            "orb",
        ]
        result = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
        assert result.returncode == 0, result.stderr
        (folder / "output.txt").write_text(result.stdout)

    folder = made_once(tmp_path_factory, "maps", make)
    return folder / "scene.map", (folder / "output.txt").read_text()
