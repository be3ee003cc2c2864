"""The colcon path: `colcon build` in a workspace of its own, then the installed node with no model_path.

The package is copied into `<tmp>/ws/src/neuroloc_ros` (without .venv, out, .git, build outputs),
built with the colcon of this interpreter's environment (colcon-common-extensions, pinned in
requirements.lock), and the installed `lib/neuroloc_ros/neuroloc_node` is started with the
environment `install/setup.sh` sets (AMENT_PREFIX_PATH, PYTHONPATH of the install; the ROS wheels
come with the interpreter): it must find the bundled model through the ament index.
"""

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from ros_probe import Probe, image_msg, scene

from neuroloc_ros.ros_client import NodeProcess, isolated_environment

ROOT = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")
PACKAGE = "neuroloc_ros"
# Not part of the package's source: the checkout's environment, outputs and caches.
TOP_LEVEL_SKIPPED = frozenset({".venv", ".git", "out", "build", "install", "log"})
SKIPPED_ANYWHERE = shutil.ignore_patterns("__pycache__", "*.egg-info", ".*_cache")
# What setup.py installs under share/neuroloc_ros, as (folder, patterns) of the source tree.
SHARED = (
    ("launch", ("*.launch.py",)),
    ("config", ("*.yaml", "*.rviz")),
    ("models", ("*.pt", "*.map")),
    ("bags/demo", ("*",)),
)
# The ROS environment a workspace's setup.sh replaces; the rest of this process's is kept.
WORKSPACE_VARIABLES = ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "PYTHONPATH", "CMAKE_PREFIX_PATH")


def _ignore(folder: str, names: list[str]) -> set[str]:
    skipped = set(SKIPPED_ANYWHERE(folder, names))
    if Path(folder).resolve() == ROOT:
        skipped |= TOP_LEVEL_SKIPPED & set(names)
    return skipped


def _base_environment() -> dict[str, str]:
    env = isolated_environment()
    for name in WORKSPACE_VARIABLES:
        env.pop(name, None)
    env["OMP_NUM_THREADS"] = "1"
    return env


def _sourced(setup_sh: Path, env: dict[str, str]) -> dict[str, str]:
    """The environment after `. install/setup.sh`, as a POSIX shell leaves it."""
    result = subprocess.run(
        ["sh", "-c", f'. "{setup_sh}" && env -0'], env=env, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    return dict(item.split("=", 1) for item in result.stdout.split("\0") if "=" in item)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A colcon workspace with this package built and installed (install/neuroloc_ros)."""
    if not COLCON.exists():
        pytest.skip(
            f"colcon not found at {COLCON}: `make setup` installs colcon-common-extensions "
            "from requirements.lock"
        )
    ws = tmp_path_factory.mktemp("colcon") / "ws"
    shutil.copytree(ROOT, ws / "src" / PACKAGE, ignore=_ignore)
    env = _base_environment() | {"COLCON_HOME": str(ws / ".colcon")}
    command = [str(COLCON), "build", "--packages-select", PACKAGE, "--event-handlers", "console_cohesion+"]
    result = subprocess.run(command, cwd=ws, env=env, capture_output=True, text=True, check=False)
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"
    return ws


@pytest.fixture(scope="module")
def install_env(workspace: Path) -> dict[str, str]:
    return _sourced(workspace / "install" / "setup.sh", _base_environment())


def test_share_holds_launch_config_models_and_the_demo_bag(workspace: Path) -> None:
    share = workspace / "install" / PACKAGE / "share" / PACKAGE
    for folder, patterns in SHARED:
        sources = sorted({p for pattern in patterns for p in (ROOT / folder).glob(pattern) if p.is_file()})
        assert sources, f"nothing to install from {folder}/"
        for source in sources:
            installed = share / folder / source.name
            assert installed.is_file(), f"{installed} not installed"
            assert installed.stat().st_size == source.stat().st_size, installed
    assert (share / "launch" / "neuroloc.launch.py").is_file()  # where `ros2 launch` looks
    assert (share / "models" / "demo.pt").is_file()
    assert (share.parent / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    lib = workspace / "install" / PACKAGE / "lib" / PACKAGE
    assert os.access(lib / "neuroloc_node", os.X_OK)


def test_install_environment_imports_the_installed_package(
    workspace: Path, install_env: dict[str, str]
) -> None:
    code = (
        "import json, neuroloc_ros\n"
        "from ament_index_python.packages import get_package_share_directory\n"
        "print(json.dumps([neuroloc_ros.__file__, get_package_share_directory('neuroloc_ros')]))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=workspace,
        env=install_env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    module, share = json.loads(result.stdout.splitlines()[-1])
    prefix = workspace / "install" / PACKAGE
    assert Path(module).is_relative_to(prefix / "lib"), module
    assert Path(share) == prefix / "share" / PACKAGE


@pytest.fixture
def installed_node(
    workspace: Path, install_env: dict[str, str], ros_domain: int
) -> Iterator[tuple[NodeProcess, Probe]]:
    """The installed neuroloc_node (no parameters at all) and a probe of it, active."""
    node = workspace / "install" / PACKAGE / "lib" / PACKAGE / "neuroloc_node"
    env = install_env | {"ROS_DOMAIN_ID": str(ros_domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = NodeProcess([str(node)], env=env)
    probe = Probe(ros_domain)
    try:
        probe.wait_active()
        yield proc, probe
    finally:
        probe.close()
        proc.stop()
        print(proc.output())


def test_installed_node_serves_the_bundled_model_from_the_ament_index(
    workspace: Path, installed_node: tuple[NodeProcess, Probe]
) -> None:
    proc, probe = installed_node
    bundled = workspace / "install" / PACKAGE / "share" / PACKAGE / "models" / "demo.pt"
    assert probe.get("model_path") == str(bundled)
    assert str(bundled) in proc.output()
    # ... and the bundled site map beside it (map_path auto), found in the same share folder.
    assert f"refining against site map {bundled.with_suffix('.map')}" in proc.output()
    # A random image cannot be verified against the map: its fallback pose is held back by the
    # default gate (confidence 0), so the gate's confidence check is switched off to see it served.
    assert probe.set(min_confidence=0.0)[0].successful
    pose = probe.pose_for(image_msg(scene(0)))
    assert pose.header.frame_id == "map"
