"""Run by test_ddp.py under torchrun: one short training run, then each rank saves its state."""

import sys
from pathlib import Path

import torch

from neuroloc_ros.data import open_dataset
from neuroloc_ros.model import ModelConfig
from neuroloc_ros.training.config import TrainConfig
from neuroloc_ros.training.trainer import Trainer


def main(scene: Path, out: Path) -> None:
    model = ModelConfig(variant="neuroloc", backbone="resnet18", feat_dim=64, input_size=32)
    cfg = TrainConfig(model=model, epochs=1, batch_size=4, lr=1e-3, validation="none", num_workers=0)
    trainer = Trainer(cfg, open_dataset("7scenes", scene, "train"), None, out / "run", progress=False)
    try:
        trainer.fit()
        rank = trainer.ctx.rank
        state = {"world_size": trainer.ctx.world_size, "steps": len(trainer.loader)}
        torch.save({"state": trainer.net.state_dict(), **state}, out / f"rank{rank}.pt")
    finally:
        trainer.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
