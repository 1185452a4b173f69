"""Initialise the image backbone from a local torchvision ResNet state dict (nothing is downloaded).

`load_torchvision_resnet(resnet, path)` reads `path` — a safetensors file, or a `torch.save`d state
dict read with `torch.load(weights_only=True)` (tensors only: no code runs) — and copies torchvision's
ResNet names into ours:

    conv1, bn1                       -> stem.0, stem.1
    layer{L}.{B}.conv{k} / bn{k}     -> stages.{L-1}.{B}.conv{k} / norm{k}
    layer{L}.{B}.downsample.{0,1}    -> stages.{L-1}.{B}.shortcut.{0,1}
    fc.*, num_batches_tracked        -> ignored

The network must have been built with `backbone_norm="frozen_batch"` (the statistics are kept, as
MapTracker's frozen-BN ResNet-50) and torchvision's block shapes: `ModelConfig.paper()` is
ResNet-50 (v1.5: the stride on the 3x3 convolution). MapTracker's own backbone is the caffe-style
ResNet-50 with deformable convolutions in stages 3-4, which this network does not have.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from histrackmap.model.backbone import FrozenBatchNorm2d, ResNet

_LAYER = re.compile(r"^layer(\d+)\.(\d+)\.(.+)$")
_RENAMES = (("downsample.0.", "shortcut.0."), ("downsample.1.", "shortcut.1."), ("bn1.", "norm1."),
            ("bn2.", "norm2."), ("bn3.", "norm3."))


class PretrainedWeightsError(ValueError):
    """A backbone weights file that does not fit the network; the message names the file and the key."""


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file or of a torch.save'd state dict (weights only, never code)."""
    path = Path(path)
    if not path.is_file():
        raise PretrainedWeightsError(f"{path}: no such backbone weights file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return dict(load_file(str(path), device="cpu"))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # not a tensors-only archive
        raise PretrainedWeightsError(f"{path}: not a state dict of tensors ({error})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PretrainedWeightsError(f"{path}: expected a state dict of tensors")
    return state


def torchvision_to_ours(name: str) -> str | None:
    """Our ResNet's parameter / buffer name for a torchvision key (None: not part of the backbone)."""
    if name.startswith("fc.") or name.endswith("num_batches_tracked"):
        return None
    if name.startswith("conv1."):
        return "stem.0." + name[len("conv1."):]
    if name.startswith("bn1."):
        return "stem.1." + name[len("bn1."):]
    match = _LAYER.match(name)
    if match is None:
        return None
    layer, block, rest = int(match.group(1)), match.group(2), match.group(3)
    for old, new in _RENAMES:
        if rest.startswith(old):
            rest = new + rest[len(old):]
            break
    return f"stages.{layer - 1}.{block}.{rest}"


def load_torchvision_resnet(resnet: ResNet, path: Path) -> int:
    """Copy the file's weights into `resnet`; returns how many tensors were loaded. Every tensor of
    `resnet` must be given, with its shape (else PretrainedWeightsError naming the key)."""
    if not any(isinstance(m, FrozenBatchNorm2d) for m in resnet.modules()):
        raise PretrainedWeightsError(f"{path}: pretrained weights need backbone_norm='frozen_batch' (the network "
                                     "uses GroupNorm, which has no running statistics)")
    state = read_state_dict(path)
    ours = resnet.state_dict()
    mapped: dict[str, torch.Tensor] = {}
    for name, tensor in state.items():
        target = torchvision_to_ours(name)
        if target is None:
            continue
        if target not in ours:
            raise PretrainedWeightsError(f"{path}: key {name} ({target}) has no place in this backbone "
                                         "(another depth or block type?)")
        if tuple(ours[target].shape) != tuple(tensor.shape):
            raise PretrainedWeightsError(f"{path}: key {name} has shape {tuple(tensor.shape)}, the backbone's "
                                         f"{target} has {tuple(ours[target].shape)}")
        mapped[target] = tensor.to(ours[target].dtype)
    missing = sorted(set(ours) - set(mapped))
    if missing:
        raise PretrainedWeightsError(f"{path}: no weights for {len(missing)} backbone tensor(s), e.g. {missing[:3]}")
    resnet.load_state_dict(mapped, strict=True)
    return len(mapped)


__all__ = ["PretrainedWeightsError", "load_torchvision_resnet", "read_state_dict", "torchvision_to_ours"]
