"""The model the node serves and its site map: loaded through Localizer, test-run before it may serve."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from msg_adapters.camera import PinholeCamera
from neuroloc_ros.data.base import metric_units
from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.localizer import LoadLog, Localizer
from neuroloc_ros.node.params import MAX_THREADS, NodeSettings, parameter_specs
from neuroloc_ros.sitemap.pipeline import MAP_BESIDE_MODEL, RefinedLocalizer, default_map_path

__all__ = ["HeldLog", "ServingModel", "load_model", "load_site_map", "node_settings"]

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServingModel:
    """A loaded model and the file it came from."""

    localizer: Localizer
    path: str
    refined: RefinedLocalizer | None = None
    map_note: str = ""
    """What was done about a site map (said once when the model starts serving)."""

    @property
    def camera(self) -> PinholeCamera | None:
        """The camera the model was trained with (None: not recorded)."""
        return self.localizer.camera

    @property
    def has_uncertainty(self) -> bool:
        """The file's outputs include a calibrated per-frame covariance and confidence."""
        return bool(self.localizer.metadata.get("uncertainty"))


def node_settings(**values: object) -> NodeSettings:
    """The node's settings with its defaults where `values` has none (checked as the node does)."""
    defaults: dict[str, object] = {spec.name: spec.default for spec in parameter_specs()}
    unknown = set(values) - set(defaults)
    if unknown:
        raise ValueError(f"not neuroloc_node parameters: {', '.join(sorted(unknown))}")
    return NodeSettings.from_values(defaults | values)


def load_model(
    settings: NodeSettings, log: LoadLog | None = None, *, localizer: Localizer | None = None
) -> ServingModel:
    """Load settings.model_path on settings.device and run it once; NeuroLocError if it fails.

    `log` receives what the Localizer chose at load (precision, threads) and the thread cap below,
    once everything loaded: a file that fails says so in one line, without them. `localizer`, the
    one already serving the same model file, is used as it is: only the site map is loaded (a map swap).
    """
    held = HeldLog()
    if localizer is None:
        localizer = _load_localizer(settings, held)
    try:
        refined, note = load_site_map(settings, localizer)
    except NeuroLocError:
        raise
    except Exception as exc:  # a map the reader's checks missed must still be one line, never a crash
        raise NeuroLocError(
            f"{settings.map_path}: site map cannot be loaded ({type(exc).__name__}: {first_line(exc)})"
        ) from None
    held.release(log or LOG.log)
    if refined is not None and not settings.num_threads:
        note += leave_a_core(localizer)
    return ServingModel(localizer, settings.model_path, refined, note)


def _load_localizer(settings: NodeSettings, log: LoadLog) -> Localizer:
    """The Localizer of settings.model_path, test-run once; NeuroLocError if it cannot serve."""
    device = settings.device
    if settings.num_threads > MAX_THREADS:
        raise NeuroLocError(f"num_threads {settings.num_threads}: at most {MAX_THREADS}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    localizer = Localizer(
        settings.model_path,
        device=device,
        num_threads=settings.num_threads or None,
        precision=settings.precision,
        log=log,
    )
    threads = settings.num_threads
    if threads and localizer.num_threads == threads and torch.get_num_threads() != threads:
        raise NeuroLocError(
            f"num_threads {settings.num_threads}: torch runs {torch.get_num_threads()} threads, "
            "this machine could not start the threads asked for"
        )
    size = localizer.input_size
    localizer.set_online_memory(False)
    try:
        localizer.predict(np.zeros((size, size, 3), np.uint8))
    except Exception as exc:  # any failure of a test run means the file cannot serve
        raise NeuroLocError(f"{settings.model_path}: test inference failed ({first_line(exc)})") from None
    localizer.set_online_memory(settings.online_memory)
    units = (localizer.metadata.get("dataset") or {}).get("units")
    if not metric_units(units):
        log(logging.WARNING, f"{settings.model_path}: poses in its training set's units, not metres: {units}")
    return localizer


class HeldLog:
    """A LoadLog that holds its lines until `release`, then passes them and every later one on."""

    def __init__(self) -> None:
        self._lines: list[tuple[int, str]] = []
        self._target: LoadLog | None = None

    def __call__(self, level: int, message: str) -> None:
        """Log now if released, else keep the line."""
        if self._target is None:
            self._lines.append((level, message))
        else:
            self._target(level, message)

    def release(self, target: LoadLog) -> None:
        """Pass the held lines to `target`, and every line from now on."""
        self._target = target
        for level, message in self._lines:
            target(level, message)
        self._lines.clear()


def leave_a_core(localizer: Localizer) -> str:
    """Cap a probed thread count at cores - 1 for the refinement's feature thread; what it did, or ''.

    The features of a frame are extracted on their own thread while the network runs
    (neuroloc_ros.sitemap.pipeline): the network on every core would make the two compete.
    """
    cores = localizer.cpu.cores
    threads = localizer.num_threads
    if cores < 2 or threads is None or threads < cores:
        return ""
    localizer.set_threads(cores - 1)
    return f"; {cores - 1} inference threads (one of the {cores} cores left to the feature thread)"


def load_site_map(settings: NodeSettings, localizer: Localizer) -> tuple[RefinedLocalizer | None, str]:
    """The site map of settings.map_path for this model, and what to say of it; NeuroLocError if unusable."""
    path = settings.site_map_path()
    if path is None:
        if settings.map_path == MAP_BESIDE_MODEL:
            beside = default_map_path(Path(settings.model_path))
            return None, f"no site map beside the model ({beside} not found): NeuroLoc alone, unrefined"
        return None, "map_path is empty: refinement off, NeuroLoc alone"
    refined = RefinedLocalizer(localizer, path, settings.refine_options)
    site = refined.site_map
    return refined, (
        f"refining against site map {path} ({site.keyframes} keyframes, {site.points} points, {site.feature})"
    )
