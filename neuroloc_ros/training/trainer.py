"""The training loop: seeded, resumable bit for bit, validated, checkpointed, distributed under torchrun.

Files in the run directory: config.yaml (the resolved config), last.pt (every checkpoint_every
epochs and at the end; `--resume` continues from it), best.pt (lowest median position error on the
validation frames), history.csv (per epoch: loss terms, learned weights, validation medians,
images/s) and training.png (the same as curves).

Reproducibility: the model is initialised from `seed`; at the start of every epoch the sampler,
the dropout RNG and the colour-jitter generator are seeded from (seed, epoch, rank) and crops from
(seed, epoch, frame). Together with the model, optimiser and loss states in last.pt this makes a
resumed run identical to an uninterrupted one on the CPU.

Validation (`validation` in the config): 'tail:F' (the default, F = 0.1) holds out the last
fraction F of each training sequence, so best.pt is never chosen on the frames a report measures;
'test' selects on the dataset's test split, as AtLoc and MapNet do (for their tables only); 'none'
skips it (then there is no best.pt and the checkpoint has no validation).

Precision: 'bf16' runs the forward pass under bfloat16 autocast on channels-last images (the Hebbian
storage and the loss stay float32); the learning rate follows `schedule` per optimiser step.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from msg_adapters.pose import rotation_error_vectors
from neuroloc_ros.checkpoint import Checkpoint, PoseStats, load_checkpoint, save_checkpoint
from neuroloc_ros.data import PoseDataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.evaluation.metrics import FrameResults, summarize
from neuroloc_ros.interrupt import Interrupted, deferred_sigint
from neuroloc_ros.model import GridSpec, NeuroLocLoss, build_model, load_backbone_weights
from neuroloc_ros.model.rotation import rotation_to_quat
from neuroloc_ros.model.uncertainty import calibrate, dropout_masks, frame_signals
from neuroloc_ros.training import distributed
from neuroloc_ros.training.config import TrainConfig, validation_fraction, write_config
from neuroloc_ros.training.precision import autocast, check_precision
from neuroloc_ros.training.schedule import learning_rate
from neuroloc_ros.training.torch_dataset import PoseImages, pose_stats
from neuroloc_ros.training.transforms import color_jitter, normalize, to_unit

TERMS = ("loss", "position", "rotation", "grid")
VALIDATION_KEYS = (
    "frames",
    "position_rmse_m",
    "orientation_rmse_rad",
    "median_position_m",
    "median_rotation_deg",
    "mean_position_m",
    "mean_rotation_deg",
    "grid_accuracy",
)


@dataclass(frozen=True)
class TrainResult:
    """Where a finished run left its files and how it went."""

    out_dir: Path
    last: Path
    best: Path | None
    epochs: int
    seconds: float
    history: list[dict[str, Any]]


class _Objective(nn.Module):
    """Network and loss in one module, so DDP averages the gradients of the loss weights too."""

    def __init__(self, net: nn.Module, loss: NeuroLocLoss) -> None:
        super().__init__()
        self.net = net
        self.loss = loss

    def forward(self, images: Tensor, targets: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        return self.loss(self.net(images), targets)


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """The RNG seed of one epoch on one rank."""
    return (seed * 1_000_003 + epoch * 7_919 + rank * 104_729) % (2**63)


def split_validation(
    cfg: TrainConfig, train_set: PoseDataset, test_set: PoseDataset | None
) -> tuple[list[int], PoseDataset | None, list[int]]:
    """(training frame indices, validation dataset, its frame indices) for cfg.validation."""
    everything = list(range(len(train_set)))
    if cfg.validation == "none":
        return everything, None, []
    if cfg.validation == "test":
        if test_set is None:
            raise NeuroLocError("train config: validation 'test' needs the dataset's test split")
        return everything, test_set, list(range(len(test_set)))
    fraction = validation_fraction(cfg.validation)
    train, held = train_set.tail_split(fraction)
    if not train:
        raise NeuroLocError(f"train config: validation {cfg.validation!r} leaves no training frames")
    return train, train_set, held


class Trainer:
    """One training run; `fit()` runs it. `step()` is the unit `neuroloc bench train` times."""

    def __init__(
        self,
        cfg: TrainConfig,
        train_set: PoseDataset,
        test_set: PoseDataset | None,
        out_dir: Path,
        *,
        progress: bool = True,
    ) -> None:
        self.cfg = cfg = cfg.resolved(train_set.name)
        self.out_dir = Path(out_dir)
        self.ctx = distributed.setup(cfg.device)
        self.progress = progress and self.ctx.is_main
        check_precision(cfg.precision, self.ctx.device)
        self.channels_last = cfg.precision == "bf16"
        train_idx, val_set, val_idx = split_validation(cfg, train_set, test_set)
        positions = train_set.positions()[train_idx]
        self.stats: PoseStats = pose_stats(positions, cfg.position_scale)
        self.grid = GridSpec.from_positions(positions, cells=cfg.grid_cells, margin=cfg.grid_margin)
        size = cfg.model.input_size
        common = {
            "cache": cfg.cache_images,
            "cache_limit_mb": cfg.cache_limit_mb,
            "progress": self.progress,
            "rotation": cfg.model.rotation,
        }
        self.train_images = PoseImages(
            train_set,
            train_idx,
            self.stats,
            self.grid,
            size,
            train=True,
            random_crops=cfg.train_crop == "random",
            seed=cfg.seed,
            **common,
        )
        self.val_images = (
            PoseImages(val_set, val_idx, self.stats, self.grid, size, train=False, **common)
            if val_set is not None and self.ctx.is_main
            else None
        )
        self.dataset_info = {
            "name": train_set.name,
            "root": str(train_set.root),
            "split": train_set.split,
            "frames": len(train_idx),
            "validation": cfg.validation,
            "camera": camera.to_dict() if (camera := train_set.camera()) is not None else None,
        }
        if "units" in train_set.info:  # SfM formats: how the poses are scaled (neuroloc info shows it)
            self.dataset_info["units"] = str(train_set.info["units"])
        torch.manual_seed(cfg.seed)
        self.net = build_model(cfg.model)
        if cfg.backbone_weights:
            load_backbone_weights(self.net, Path(cfg.backbone_weights))
        self.loss = NeuroLocLoss(cfg.loss_alpha, cfg.loss_beta, cfg.loss_gamma)
        self.net.to(self.ctx.device)
        if self.channels_last:
            self.net.to(memory_format=torch.channels_last)
        self.loss.to(self.ctx.device)
        self.objective = distributed.wrap(_Objective(self.net, self.loss), self.ctx)
        self.optimizer = torch.optim.Adam(
            [
                {"params": self.net.parameters(), "weight_decay": cfg.weight_decay},
                {"params": self.loss.parameters(), "weight_decay": 0.0},
            ],
            lr=cfg.lr,
        )
        self.sampler = DistributedSampler(
            self.train_images,
            num_replicas=self.ctx.world_size,
            rank=self.ctx.rank,
            shuffle=True,
            seed=cfg.seed,
        )
        workers = cfg.num_workers
        if workers is None:
            workers = 0 if self.train_images.cached else min(4, os.cpu_count() or 1)
        per_rank = len(self.sampler)
        self.loader = DataLoader(
            self.train_images,
            batch_size=cfg.batch_size,
            sampler=self.sampler,
            num_workers=workers,
            drop_last=per_rank > cfg.batch_size,
            pin_memory=self.ctx.device.type == "cuda",
        )
        self.jitter = torch.Generator()
        self.steps_per_epoch = max(1, len(self.loader))
        self.step_count = 0
        self.start_epoch = 0
        self.best: float | None = None
        self.history: list[dict[str, Any]] = []
        self.validation: dict[str, Any] | None = None
        self.uncertainty: dict[str, list[float]] | None = None

    # -- one step -------------------------------------------------------------------------------

    def prepare(self, images: Tensor, train: bool) -> Tensor:
        """uint8 B x 3 x S x S -> normalised float on the device (jittered when training)."""
        x = to_unit(images.to(self.ctx.device, non_blocking=True))
        if train and any(self.cfg.color_jitter):
            x = color_jitter(x, self.cfg.color_jitter, self.jitter)
        x = normalize(x, self.cfg.image_mean, self.cfg.image_std)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def step(self, images: Tensor, targets: dict[str, Tensor]) -> dict[str, float]:
        """One optimiser step on a uint8 batch and its targets; returns the loss terms."""
        cfg = self.cfg
        self.objective.train()
        rate = learning_rate(
            cfg.lr,
            cfg.schedule,
            self.step_count,
            cfg.epochs * self.steps_per_epoch,
            round(cfg.warmup_epochs * self.steps_per_epoch),
        )
        for group in self.optimizer.param_groups:
            group["lr"] = rate
        x = self.prepare(images, train=True)
        targets = {k: v.to(self.ctx.device, non_blocking=True) for k, v in targets.items()}
        with autocast(cfg.precision, self.ctx.device):
            total, terms = self.objective(x, targets)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.step_count += 1
        distributed.average_buffers(self.net, self.ctx)
        return {"loss": float(total.detach()), **{k: float(v.detach()) for k, v in terms.items()}}

    # -- epochs ---------------------------------------------------------------------------------

    def seed_epoch(self, epoch: int) -> None:
        """Seed everything random in `epoch` (sampler order, crops, dropout, jitter)."""
        seed = epoch_seed(self.cfg.seed, epoch, self.ctx.rank)
        torch.manual_seed(seed)
        self.jitter.manual_seed(seed)
        self.sampler.set_epoch(epoch)
        self.train_images.set_epoch(epoch)

    def run_epoch(self, epoch: int) -> dict[str, float]:
        """Train one epoch; returns the mean loss terms and images/s."""
        self.seed_epoch(epoch)
        sums = dict.fromkeys(TERMS, 0.0)
        images_seen = 0
        start = time.perf_counter()
        bar = tqdm(
            self.loader,
            desc=f"epoch {epoch + 1}/{self.cfg.epochs}",
            unit="batch",
            file=sys.stderr,
            disable=not self.progress,
            leave=False,
        )
        for images, targets in bar:
            terms = self.step(images, targets)
            n = images.shape[0]
            images_seen += n
            for k in TERMS:
                sums[k] += terms[k] * n
            rate = images_seen * self.ctx.world_size / (time.perf_counter() - start)
            bar.set_postfix(
                loss=f"{terms['loss']:.3f}",
                pos=f"{terms['position']:.3f}",
                rot=f"{terms['rotation']:.3f}",
                grid=f"{terms['grid']:.3f}",
                img_s=f"{rate:.1f}",
            )
        seconds = time.perf_counter() - start
        means = {k: v / max(images_seen, 1) for k, v in sums.items()}
        return {**means, "images_per_s": images_seen * self.ctx.world_size / seconds, "seconds": seconds}

    @torch.no_grad()
    def validate(self, calibrate_uncertainty: bool | None = None) -> dict[str, Any] | None:
        """Validation metrics of the current weights (None without validation frames).

        With the config's `uncertainty` (or calibrate_uncertainty=True) it also fits the per-frame
        uncertainty calibration on the same frames (self.uncertainty).
        """
        if self.val_images is None:
            return None
        fit = self.cfg.uncertainty if calibrate_uncertainty is None else calibrate_uncertainty
        loader = DataLoader(self.val_images, batch_size=self.cfg.batch_size, shuffle=False)
        self.net.eval()
        out: dict[str, list[Tensor]] = {"position": [], "rotation": [], "grid": [], "signals": []}
        masks = dropout_masks(self.cfg.model.feat_dim).to(self.ctx.device)
        std = torch.tensor(self.stats.std, device=self.ctx.device)
        for images, _ in loader:
            with autocast(self.cfg.precision, self.ctx.device):
                x = self.net.features(self.prepare(images, train=False))
                pred = self.net.heads(x)
                if fit:
                    masked = self.net.masked_heads(x, masks)
                    out["signals"].append(frame_signals(pred, masked, self.cfg.model.rotation, std).cpu())
            for k in ("position", "rotation", "grid"):
                out[k].append(pred[k].float().cpu())
        self.net.train()
        mean, std_np = np.asarray(self.stats.mean), np.asarray(self.stats.std)
        position = torch.cat(out["position"]).double().numpy() * std_np + mean
        grid_position = torch.cat(out["grid"]).double().numpy() * std_np + mean
        orientation = rotation_to_quat(torch.cat(out["rotation"]), self.cfg.model.rotation).double().numpy()
        dataset, idx = self.val_images.dataset, self.val_images.indices
        true_position = dataset.positions()[idx]
        frames = FrameResults(
            timestamps_ns=np.zeros(len(idx), dtype=np.int64),
            sequence=np.array([dataset.frames[i].sequence for i in idx]),
            true_position=true_position,
            true_orientation=dataset.orientations()[idx],
            pred_position=position,
            pred_orientation=orientation,
            true_grid_index=self.grid.index(true_position),
            pred_grid_index=self.grid.index(grid_position),
        )
        if fit:
            self.uncertainty = calibrate(
                torch.cat(out["signals"]),
                torch.from_numpy(position - true_position),
                torch.from_numpy(rotation_error_vectors(frames.true_orientation, frames.pred_orientation)),
            )
        summary = summarize(frames)
        return {k: summary[k] for k in VALIDATION_KEYS}

    # -- checkpoints ----------------------------------------------------------------------------

    def checkpoint(self, epochs_done: int) -> Checkpoint:
        """The run's state after `epochs_done` epochs."""
        return Checkpoint(
            model_config=self.cfg.model.to_dict(),
            state_dict={k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            pose_stats=self.stats,
            grid=self.grid.to_dict(),
            normalization={"mean": list(self.cfg.image_mean), "std": list(self.cfg.image_std)},
            dataset=self.dataset_info,
            validation=self.validation,
            uncertainty=self.uncertainty,
            train_state={
                "epoch": epochs_done,
                "step": self.step_count,
                "optimizer": self.optimizer.state_dict(),
                "loss": {k: v.detach().cpu() for k, v in self.loss.state_dict().items()},
                "config": self.cfg.to_dict(),
                "best": self.best,
                "history": self.history,
            },
        )

    def resume(self) -> None:
        """Continue from out_dir/last.pt (same model config required)."""
        path = self.out_dir / "last.pt"
        ckpt = load_checkpoint(path)
        state = ckpt.train_state or {}
        if ckpt.model_config != self.cfg.model.to_dict():
            raise NeuroLocError(f"{path}: its model config differs from this run's; cannot resume")
        if "optimizer" not in state:
            raise NeuroLocError(f"{path}: has no training state to resume from")
        self.net.load_state_dict(ckpt.state_dict)
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.start_epoch = int(state["epoch"])
        self.step_count = int(state.get("step", self.start_epoch * self.steps_per_epoch))
        self.best = state["best"]
        self.history = list(state["history"])
        self.validation = ckpt.validation
        self.uncertainty = ckpt.uncertainty

    def fit(self) -> TrainResult:
        """Train from start_epoch to cfg.epochs; returns where the checkpoints are."""
        cfg, main = self.cfg, self.ctx.is_main
        last, best = self.out_dir / "last.pt", self.out_dir / "best.pt"
        if main:
            write_config(cfg, self.out_dir)
        start = time.perf_counter()
        epochs = tqdm(
            range(self.start_epoch, cfg.epochs),
            desc="training",
            unit="epoch",
            file=sys.stderr,
            disable=not self.progress,
            initial=self.start_epoch,
            total=cfg.epochs,
        )
        for epoch in epochs:
            record: dict[str, Any] = {"epoch": epoch + 1, **self.run_epoch(epoch)}
            if not math.isfinite(record["loss"]):
                raise NeuroLocError(
                    f"training diverged: the loss of epoch {epoch + 1} is {record['loss']} (not finite); "
                    f"stopped ({self.kept()})"
                )
            record.update({k: float(getattr(self.loss, k).detach()) for k in ("alpha", "beta", "gamma")})
            record["lr"] = self.optimizer.param_groups[0]["lr"]
            if self.net.hebbian is not None:
                record["eta"] = float(self.net.hebbian.eta().detach())
            done = epoch + 1
            final = done == cfg.epochs
            if main and (done % cfg.validate_every == 0 or final):
                validation = self.validate()
                if validation is not None:
                    self.validation = validation
                    record["val_median_position_m"] = validation["median_position_m"]
                    record["val_median_rotation_deg"] = validation["median_rotation_deg"]
                    if self.best is None or validation["median_position_m"] < self.best:
                        self.best = validation["median_position_m"]
                        with deferred_sigint():
                            save_checkpoint(best, self.checkpoint(done))
            self.history.append(record)
            if main:
                epochs.set_postfix(loss=f"{record['loss']:.3f}", img_s=f"{record['images_per_s']:.1f}")
                with deferred_sigint():  # Ctrl-C waits for the files: last.pt is never half written
                    if done % cfg.checkpoint_every == 0 or final:
                        save_checkpoint(last, self.checkpoint(done))
                        self.start_epoch = done
                    write_history(self.history, self.out_dir)
            distributed.barrier(self.ctx)
        seconds = time.perf_counter() - start
        if main and self.history:
            plot_history(self.history, self.out_dir / "training.png")
        return TrainResult(
            self.out_dir, last, best if best.is_file() else None, cfg.epochs, seconds, self.history
        )

    def kept(self) -> str:
        """What a stopped run leaves: last.pt and the epoch it holds, for the one-line message."""
        last = self.out_dir / "last.pt"
        if not last.is_file():
            return "no checkpoint was written"
        return f"{last} holds epoch {self.start_epoch}; --resume continues from it"

    def close(self) -> None:
        """Leave the process group (if any)."""
        distributed.teardown(self.ctx)


def write_history(history: list[dict[str, Any]], out_dir: Path) -> Path:
    """history.csv: one row per epoch."""
    path = out_dir / "history.csv"
    columns = list(dict.fromkeys(k for row in history for k in row))
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, columns)
        writer.writeheader()
        writer.writerows(history)
    return path


def plot_history(history: list[dict[str, Any]], path: Path) -> None:
    """training.png: loss terms and validation medians over the epochs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [row["epoch"] for row in history]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for k in TERMS:
        left.plot(epochs, [row[k] for row in history], label=k)
    left.set_xlabel("epoch")
    left.set_ylabel("training loss (L1 terms unweighted)")
    left.legend()
    validated = [row for row in history if "val_median_position_m" in row]
    if validated:
        x = [row["epoch"] for row in validated]
        right.plot(x, [row["val_median_position_m"] for row in validated], "o-", label="median m")
        right.set_ylabel("validation median position error (m)")
        twin = right.twinx()
        twin.plot(x, [row["val_median_rotation_deg"] for row in validated], "s--", c="C1")
        twin.set_ylabel("validation median rotation error (deg)")
    right.set_xlabel("epoch")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(
    cfg: TrainConfig,
    train_set: PoseDataset,
    test_set: PoseDataset | None,
    out_dir: Path,
    *,
    resume: bool = False,
    progress: bool = True,
) -> TrainResult:
    """Run (or with `resume`, continue) a training run into out_dir."""
    trainer = Trainer(cfg, train_set, test_set, out_dir, progress=progress)
    try:
        if resume:
            trainer.resume()
        return trainer.fit()
    except KeyboardInterrupt:
        raise Interrupted(f"training interrupted; {trainer.kept()}") from None
    finally:
        trainer.close()
