"""Which torch device a process runs the network on: the one place that asks whether CUDA is there."""

from __future__ import annotations

import torch

def resolve_device(device: str | torch.device) -> torch.device:
    """"auto": `cuda` when this process sees a GPU (which `CUDA_VISIBLE_DEVICES` narrows), else `cpu`;
    "cuda" (or "cuda:N") without one is a ValueError that says so."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    resolved = torch.device(device)
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device}: this process sees no CUDA device (use 'auto' to fall back to the CPU)")
    return resolved


__all__ = ["resolve_device"]
