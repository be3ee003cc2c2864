"""Files on disk, below every layer that writes or reads them (the checkpoint, the network, the model file).

`file_mode` is the mode a new file gets; `is_torchscript` tells a TorchScript archive by its zip
entries; `read_torch_file` reads a torch file of tensors and plain data without running a pickle.
torch is imported inside `read_torch_file` only, so the model file's contract, which imports this
module, stays free of torch when imported.
"""

from __future__ import annotations

import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

from neuroloc_ros.errors import NeuroLocError, first_line

__all__ = ["file_mode", "is_torchscript", "read_torch_file"]


def file_mode() -> int:
    """The mode a new file gets from `open`: 0o666 less the process's umask."""
    mask = os.umask(0o022)  # read by setting it: os has no getter; restored at once
    os.umask(mask)
    return 0o666 & ~mask


def is_torchscript(path: Path) -> bool:
    """Whether `path` is a TorchScript archive (torch.jit.save), judged by its zip entries."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any(name.rsplit("/", 1)[-1] == "constants.pkl" for name in archive.namelist())
    except (zipfile.BadZipFile, OSError, EOFError):
        return False


def read_torch_file(path: Path, what: str) -> Any:
    """torch.load(weights_only=True) of a file of tensors and plain data, without torch's warnings.

    A pickled object is refused unread (a pickle is never run); a TorchScript archive, an empty,
    corrupt or foreign file raise a one-line NeuroLocError "PATH: not a readable WHAT (...)".
    """
    import torch

    path = Path(path)
    if is_torchscript(path):
        raise NeuroLocError(f"{path}: not a readable {what} (it is an exported TorchScript model)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        why = (
            f"it holds a pickled {found[1]}; only tensors and plain data are loaded"
            if found
            else "not a torch.save file of tensors and plain data"
        )
        raise NeuroLocError(f"{path}: not a readable {what} ({why})") from None
    except EOFError:
        raise NeuroLocError(f"{path}: not a readable {what} (empty or truncated)") from None
    except Exception as exc:
        reason = re.sub(r"\x1b\[[0-9;]*m", "", first_line(exc))[:100]
        raise NeuroLocError(
            f"{path}: not a readable {what} (corrupt or truncated: {type(exc).__name__}: {reason})"
        ) from None
