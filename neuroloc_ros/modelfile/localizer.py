"""Running a model file on RGB arrays: the one entry point for node, bag tools and evaluation.

`Localizer` reads the file (neuroloc_ros.modelfile.reader) and loads it in the runtime its suffix
chooses: TorchScript (neuroloc_ros.modelfile.torchscript) or ONNX Runtime
(neuroloc_ros.modelfile.onnx_runtime). A frozen float32 module on the CPU also gets a form for
single frames with fused oneDNN convolutions (neuroloc_ros.modelfile.onednn), kept where it
measures faster at load.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from neuroloc_ros.errors import NeuroLocError, first_line
from neuroloc_ros.modelfile.contract import ONLINE_MEMORY_METHOD, file_sha256, is_onnx_path
from neuroloc_ros.modelfile.cpu import cpu_info
from neuroloc_ros.modelfile.onednn import fuse_convolutions
from neuroloc_ros.modelfile.precision import (
    AS_STORED,
    AUTO,
    cast_torchscript,
    check_precision,
    median_ms,
    medians_ms,
    probe_threads,
    run_precision,
    stored_precision,
)
from neuroloc_ros.modelfile.prediction import Prediction
from neuroloc_ros.modelfile.reader import ModelFile, model_meta
from neuroloc_ros.modelfile.torchscript import load_torchscript

if TYPE_CHECKING:
    from neuroloc_ros.modelfile.onnx_runtime import OnnxModel

LOG = logging.getLogger(__name__)
FUSED_MARGIN = 0.05
"""The fused single-frame form serves only when it is at least 5 % faster than the module at load."""
LoadLog = Callable[[int, str], None]
"""Where Localizer says what it chose at load: (logging level, one line)."""

__all__ = [
    "FUSED_MARGIN",
    "LoadLog",
    "Localizer",
    "NonFiniteOutputError",
    "Prediction",
    "non_finite_frames",
    "uncertainty_columns",
]


class NonFiniteOutputError(NeuroLocError):
    """The model gave a NaN or infinite output; `frames` are the batch indices (never published)."""

    def __init__(self, message: str, frames: list[int]) -> None:
        super().__init__(message)
        self.frames = frames


class Localizer:
    """An exported model: TorchScript (torch.jit.load, under torch.inference_mode) or ONNX.

    The file's suffix chooses the runtime: `.onnx` runs in ONNX Runtime (neuroloc_ros.modelfile.onnx_runtime).
    """

    def __init__(
        self,
        path: Path,
        device: str = "cpu",
        num_threads: int | None = None,
        *,
        precision: str = AUTO,
        probe: bool = True,
        log: LoadLog | None = None,
    ) -> None:
        """Load `path`; `precision` and `num_threads` (None: probed) as in neuroloc_ros.modelfile.precision.

        `probe=False` skips the thread probe (a file only checked, never served); `log` receives the
        INFO / WARN lines of what was chosen at load (default: this module's logger).
        """
        self.path = Path(path)
        check_precision(precision)
        self._log = log or LOG.log
        self.file = ModelFile.read(self.path)
        self.metadata, self.input_size, self.grid = self.file.metadata, self.file.input_size, self.file.grid
        self.camera = self.file.camera
        self.sha256 = file_sha256(self.path)
        self.cpu = cpu_info()
        self.stored_precision = stored_precision(self.path, self.metadata)
        on_cpu = str(device).startswith("cpu")
        castable = not is_onnx_path(self.path) and not self.metadata.get("frozen")
        requested = AS_STORED if precision == AUTO and not on_cpu else precision  # auto is the CPU's choice
        self.precision, problem = run_precision(
            self.path, requested, self.stored_precision, castable=castable, cpu=self.cpu
        )
        self.num_threads: int | None = None
        self._onnx: OnnxModel | None = None  # made below with num_threads, which set_threads applies
        if num_threads is not None:
            self.set_threads(num_threads)
        self.module: torch.jit.ScriptModule | None = None
        self._single: torch.jit.ScriptModule | None = None  # single frames, where faster (_fuse_single)
        if is_onnx_path(self.path):
            from neuroloc_ros.modelfile.onnx_runtime import OnnxModel

            self.runtime = "onnxruntime"
            self._onnx = OnnxModel(self.path, self.metadata, device, num_threads or torch.get_num_threads())
            self._run = self._onnx.run
        else:
            self.runtime = "torchscript"
            try:
                self.device = torch.device(device)
            except (RuntimeError, ValueError) as exc:
                raise NeuroLocError(
                    f"{self.path}: cannot load the model on {device} ({first_line(exc)})"
                ) from None
            self.module = load_torchscript(self.path, self.metadata, self.device)
            _check_weights_precision(self.path, self.module, self.stored_precision)
            if self.precision != self.stored_precision:
                self.module = cast_torchscript(self.module, self.precision)
                why = "as asked" if precision != AUTO else f"no native bf16 on {self.cpu.describe()}"
                self._log(
                    logging.INFO,
                    f"{self.path.name}: stored in {self.stored_precision}, runs in {self.precision} ({why}): "
                    "weights cast at load, module frozen",
                )
            self._run = self._run_torchscript
            frozen = bool(self.metadata.get("frozen")) or self.precision != self.stored_precision
            if probe and on_cpu and frozen and self.precision == "fp32":
                self._single = self._fused_single()
        if problem:
            self._log(logging.WARNING, problem)
        elif on_cpu and self.precision == "bf16" and not self.cpu.native_bf16:
            self._log(logging.WARNING, self._bf16_cost(castable))
        if num_threads is None:
            self._choose_threads(probe and on_cpu)  # single frames: the fused form, where there is one
        if self._single is not None:
            self._keep_single_if_faster()

    def _sample(self) -> np.ndarray:
        """A black frame of the model's input size, for the load-time probes."""
        return np.zeros((1, self.input_size, self.input_size, 3), np.uint8)

    def _bf16_cost(self, castable: bool) -> str:
        """The WARN line of a bf16 model on a CPU without native bf16, with its cost measured here."""
        sample, size = self._sample(), self.input_size
        slow = median_ms(lambda: self._run(sample))
        line = f"{self.path.name}: runs in bf16 on a CPU without native bf16 ({self.cpu.describe()}): "
        if not castable:
            return line + f"{slow:.1f} ms per {size}x{size} frame measured at load"
        fp32 = cast_torchscript(load_torchscript(self.path, self.metadata, self.device), "fp32")
        fast = median_ms(lambda: self._forward(fp32, sample))
        return line + (
            f"{slow:.1f} ms per {size}x{size} frame measured at load, {fast:.1f} ms in fp32 "
            f"({slow / fast:.1f}x slower; precision auto runs it in fp32)"
        )

    def _fused_single(self) -> torch.jit.ScriptModule | None:
        """The module's fused oneDNN form for single frames (modelfile.onednn), if it computes the same.

        None, with one INFO line saying why, when the graph is not one it can follow, PyTorch's
        internal operators fail, or its outputs differ from the module's on a test image.
        """
        assert self.module is not None
        sample = self._test_image()
        try:
            expected = self._forward(self.module, sample)
        except RuntimeError as exc:
            raise NeuroLocError(f"{self.path}: the model fails on a test image ({first_line(exc)})") from None
        try:
            fused = fuse_convolutions(self.module, self.input_size)
            got = None if fused is None else self._forward(fused, sample)
        except Exception as exc:  # PyTorch's internal operators: any failure means serving without them
            self._log(logging.INFO, f"{self.path.name}: no fused oneDNN convolutions ({first_line(exc)})")
            return None
        if fused is None or got is None:
            why = "its graph is not one whose convolutions it can follow"
            self._log(logging.INFO, f"{self.path.name}: no fused oneDNN convolutions ({why})")
            return None
        if not _same_outputs(expected, got):
            line = f"{self.path.name}: fused oneDNN convolutions differ from the module's outputs, unused"
            self._log(logging.INFO, line)
            return None
        return fused

    def _keep_single_if_faster(self) -> None:
        """Keep the fused form only if FUSED_MARGIN faster at the thread count now set; one INFO line.

        The two are timed in alternation (precision.medians_ms), so that a change in the machine's
        load favours neither.
        """
        module, single, sample = self.module, self._single, self._test_image()
        assert module is not None
        assert single is not None
        plain_ms, fused_ms = medians_ms(
            [lambda: self._forward(module, sample), lambda: self._forward(single, sample)]
        )
        use = fused_ms <= plain_ms * (1.0 - FUSED_MARGIN)
        verb = "run" if use else "do not run"
        self._log(
            logging.INFO,
            f"{self.path.name}: single frames {verb} with fused oneDNN convolutions "
            f"({fused_ms:.1f} ms against {plain_ms:.1f} ms per frame at {torch.get_num_threads()} threads)",
        )
        if not use:
            self._single = None

    def _test_image(self) -> np.ndarray:
        """A textured frame of the model's input size (fixed seed), for the fused form's checks."""
        return np.random.default_rng(0).integers(0, 256, (1, self.input_size, self.input_size, 3), np.uint8)

    @property
    def fused_single_frames(self) -> bool:
        """Whether single frames run through the fused oneDNN form (neuroloc_ros.modelfile.onednn)."""
        return self._single is not None

    def set_threads(self, threads: int) -> None:
        """Run inference on `threads` CPU threads (above the core count: accepted, with a WARN)."""
        if threads < 1:
            raise NeuroLocError(f"num_threads {threads} must be at least 1")
        if threads > self.cpu.cores:
            self._log(
                logging.WARNING,
                f"num_threads {threads} is above the {self.cpu.cores} cores of this CPU: accepted, but "
                f"the threads compete for the cores (usually slower than {self.cpu.cores})",
            )
        self._apply_threads(threads)

    def _apply_threads(self, threads: int) -> None:
        """`threads` for torch and, for an ONNX file, its ONNX Runtime session."""
        self.num_threads = threads
        torch.set_num_threads(threads)
        if self._onnx is not None:
            self._onnx.set_threads(threads)

    @property
    def runtime_threads(self) -> int:
        """The threads the runtime itself is set to: its ONNX Runtime session's, else torch's."""
        if self._onnx is not None:
            return int(self._onnx.session.get_session_options().intra_op_num_threads)
        return torch.get_num_threads()

    def _choose_threads(self, probe: bool) -> None:
        """The thread count when none is given: probed (neuroloc_ros.modelfile.precision.probe_threads).

        No probe on one core, with OMP_NUM_THREADS set in the environment, or `probe` False:
        torch's count then (an ONNX file's session was made with it).
        """
        pinned = "OMP_NUM_THREADS" in os.environ
        if not probe or self.cpu.cores < 2 or pinned:
            self.num_threads = torch.get_num_threads()
            return
        sample = self._sample()
        self.num_threads, timings = probe_threads(
            lambda: self._run(sample), self.cpu.cores, apply=self._apply_threads
        )
        measured = ", ".join(f"{n}: {ms:.1f} ms" for n, ms in timings.items())
        self._log(
            logging.INFO,
            f"{self.path.name}: {self.num_threads} inference threads, the fewest within 10 % of the "
            f"fastest at load ({measured} per {self.input_size}x{self.input_size} frame)",
        )

    @property
    def writable_storage(self) -> bool:
        """Whether `set_online_memory(True)` can work: unfrozen files and `--online-memory` exports.

        Asked of the loaded module (does it have the method?), never of the metadata's flags.
        """
        return self.module is not None and hasattr(self.module, ONLINE_MEMORY_METHOD)

    def report_meta(self) -> dict[str, Any]:
        """`model_meta` of this model."""
        return model_meta(self.path, self.metadata, self.sha256)

    def set_online_memory(self, enabled: bool) -> None:
        """Keep writing the Hebbian storage at inference (a no-op for variants without one).

        Refused (NeuroLocError, with the reason) on a file whose storage is fixed: a frozen export
        without `--online-memory`, or an ONNX file. Turning it off always works. Turning it on ends
        the fused single-frame form for good (its storage is a copy that would not learn; it does
        not come back when the storage stops learning, until the file is loaded again).
        """
        if not self.writable_storage:
            if enabled:
                advice = (
                    "ONNX files have none; serve a TorchScript file exported with "
                    "`neuroloc export --online-memory`"
                    if self.runtime == "onnxruntime"
                    else "export the model with `neuroloc export --online-memory`"
                )
                kind = "an ONNX file" if self.runtime == "onnxruntime" else "a frozen file"
                raise NeuroLocError(
                    f"{self.path}: online_memory needs a writable Hebbian storage, and this is {kind} "
                    f"whose storage is fixed ({advice})"
                )
            return
        assert self.module is not None
        if enabled:
            self._single = None
        try:
            getattr(self.module, ONLINE_MEMORY_METHOD)(enabled)
        except Exception as exc:  # a module of another maker: its method may fail in any way
            raise NeuroLocError(f"{self.path}: set_online_memory failed ({first_line(exc)})") from None

    def _run_torchscript(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Run the module (single frames: its fused form, where kept); on the CPU without profiling.

        TorchScript's profiling executor has no fuser to apply on the CPU, and its first two calls
        per input shape (profiling, then specialising) cost up to a second, again for every new
        image size; the steady state is the same (measured in README "Measured numbers").
        """
        assert self.module is not None
        single = self._single  # read once: set_online_memory may drop it from another thread
        module = single if single is not None and batch.shape[0] == 1 else self.module
        return self._forward(module, batch)

    def _forward(self, module: torch.jit.ScriptModule, batch: np.ndarray) -> dict[str, np.ndarray]:
        """`module` on `batch` on this Localizer's device and thread count."""
        if self.num_threads is not None and torch.get_num_threads() != self.num_threads:
            torch.set_num_threads(self.num_threads)  # another Localizer (or thread) may have changed it
        optimize = self.device.type != "cpu"
        with torch.inference_mode(), torch.jit._fuser.optimized_execution(optimize):
            out = module(torch.from_numpy(np.ascontiguousarray(batch)).to(self.device))
        return {name: value.cpu().numpy() for name, value in out.items()}

    def predict(self, rgb: np.ndarray) -> Prediction:
        """uint8 RGB (H, W, 3) or (B, H, W, 3) of any size -> Prediction with batch dimension."""
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8:
            kind = rgb.dtype if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise NeuroLocError(f"{self.path.name}: input must be a uint8 numpy array, got {kind}")
        if rgb.ndim not in (3, 4) or rgb.shape[-1] != 3:
            raise NeuroLocError(
                f"{self.path.name}: input must be RGB of shape (H, W, 3) or (B, H, W, 3), got {rgb.shape}"
            )
        batch = rgb if rgb.ndim == 4 else rgb[None]
        if min(batch.shape[:3]) == 0:
            raise NeuroLocError(f"{self.path.name}: input has an empty dimension, shape {rgb.shape}")
        try:
            out = self._run(batch)
        except RuntimeError as exc:
            _, height, width, _ = batch.shape
            raise NeuroLocError(
                f"{self.path}: cannot serve {width}x{height} RGB images ({first_line(exc)})"
            ) from None
        optional = {k: out[k].astype(np.float64) for k in ("covariance", "confidence") if k in out}
        prediction = Prediction(
            position=out["position"].astype(np.float64),
            orientation_wxyz=out["orientation_wxyz"].astype(np.float64),
            grid_center=out["grid_center"].astype(np.float64),
            grid_index=out["grid_index"].astype(np.int64),
            **optional,
        )
        bad = non_finite_frames(prediction)
        if bad:
            finite = bool(np.isfinite(prediction.orientation_wxyz[bad[0]]).all())
            what = "zero-norm quaternion" if finite and _zero_norm(prediction)[bad[0]] else "non-finite pose"
            raise NonFiniteOutputError(f"{self.path.name}: {what} for image {bad[0]} of the batch", bad)
        return prediction


def _same_outputs(expected: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> bool:
    """The same named outputs, equal to float32 rounding (1e-4 relative and absolute), indices exact."""
    if expected.keys() != got.keys():
        return False
    return all(
        expected[k].shape == got[k].shape and np.allclose(expected[k], got[k], rtol=1e-4, atol=1e-4)
        for k in expected
    )


def uncertainty_columns(pred: Prediction) -> dict[str, np.ndarray]:
    """Per-frame report columns of a prediction's uncertainty ({} for models without it)."""
    if pred.covariance is None or pred.confidence is None:
        return {}
    variances = np.diagonal(pred.covariance, axis1=1, axis2=2)
    return {
        "sigma_position_m": np.sqrt(variances[:, :3].mean(axis=1)),
        "sigma_rotation_deg": np.degrees(np.sqrt(variances[:, 3:].mean(axis=1))),
        "confidence": pred.confidence,
    }


def _zero_norm(pred: Prediction) -> np.ndarray:
    """Per frame: whether the quaternion is too short to normalise (a model's broken output)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return np.asarray(np.linalg.norm(pred.orientation_wxyz, axis=1) < 1e-6)


def non_finite_frames(pred: Prediction) -> list[int]:
    """Batch indices whose pose (or covariance, confidence) is not finite, or whose quaternion is zero."""
    ok = np.isfinite(pred.position).all(axis=1) & np.isfinite(pred.orientation_wxyz).all(axis=1)
    ok &= ~_zero_norm(pred)
    if pred.covariance is not None:
        ok &= np.isfinite(pred.covariance).all(axis=(1, 2))
    if pred.confidence is not None:
        ok &= np.isfinite(pred.confidence)
    return np.flatnonzero(~ok).tolist()


def _check_weights_precision(path: Path, module: torch.jit.ScriptModule, stored: str) -> None:
    """NeuroLocError when the weights are not in the precision the metadata records.

    A file's metadata saying fp32 over bf16 weights would run bf16 while every report said fp32.
    The weights are the state dict of an unfrozen file, the tensor constants of a frozen one. The
    other way round is not checked: a frozen bf16 file may hold float32 constants it casts.
    """
    tensors = list(module.state_dict().values())
    if not tensors:
        constants = module.graph.findAllNodes("prim::Constant")
        tensors = [n.output().toIValue() for n in constants if n.output().type().kind() == "TensorType"]
    kinds = {t.dtype for t in tensors if isinstance(t, torch.Tensor) and t.is_floating_point()}
    half = kinds & {torch.bfloat16, torch.float16}
    if stored == "fp32" and half:
        found = ", ".join(sorted(str(k).removeprefix("torch.") for k in half))
        raise NeuroLocError(
            f"{path}: metadata precision fp32, but the weights are {found} (a mislabelled file)"
        )
