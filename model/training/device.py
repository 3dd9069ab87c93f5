"""The torch device a user names, checked before any work starts."""

from __future__ import annotations

import torch


def check_device(device: str) -> torch.device:
    """torch.device(device), or a one-sentence ValueError for a name torch does not know or a
    device this build or machine does not have (e.g. cuda with the CPU build of torch)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}; expected cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            have = "this is the CPU build of torch" if torch.version.cuda is None else "no GPU is visible"
            raise ValueError(f"--device {device} needs a CUDA GPU, but {have}; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} GPU(s)")
    elif dev.type != "cpu":
        raise ValueError(f"--device {device} is not supported; expected cpu or cuda")
    return dev
