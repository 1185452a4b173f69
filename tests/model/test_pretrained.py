"""Backbone initialisation from a local torchvision ResNet state dict (names mapped, nothing downloaded)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from histrackmap.model.backbone import FrozenBatchNorm2d, ResNet
from histrackmap.model.config import ModelConfig
from histrackmap.model.pretrained import PretrainedWeightsError, load_torchvision_resnet, torchvision_to_ours


def _bottleneck_config() -> ModelConfig:
    """A ResNet-50-shaped backbone (bottlenecks, depths 3/4/6/3), narrow so the test stays small."""
    return dataclasses.replace(ModelConfig.tiny(), backbone_bottleneck=True, backbone_depths=(3, 4, 6, 3),
                               backbone_widths=(8, 16, 16, 16), backbone_stem_channels=8, norm_groups=4,
                               backbone_norm="frozen_batch")


def _torchvision_names(resnet: ResNet) -> dict[str, str]:
    """torchvision key -> ours, for every tensor of `resnet` (the inverse of the mapping under test)."""
    inverse = {}
    for ours in resnet.state_dict():
        if ours.startswith("stem.0."):
            name = "conv1." + ours[len("stem.0."):]
        elif ours.startswith("stem.1."):
            name = "bn1." + ours[len("stem.1."):]
        else:
            _, stage, block, rest = ours.split(".", 3)
            rest = rest.replace("shortcut.", "downsample.").replace("norm", "bn")
            name = f"layer{int(stage) + 1}.{block}.{rest}"
        inverse[name] = ours
    return inverse


def test_torchvision_names_map_onto_our_resnet() -> None:
    assert torchvision_to_ours("conv1.weight") == "stem.0.weight"
    assert torchvision_to_ours("bn1.running_var") == "stem.1.running_var"
    assert torchvision_to_ours("layer3.5.conv2.weight") == "stages.2.5.conv2.weight"
    assert torchvision_to_ours("layer1.0.downsample.1.bias") == "stages.0.0.shortcut.1.bias"
    assert torchvision_to_ours("layer2.1.bn3.weight") == "stages.1.1.norm3.weight"
    assert torchvision_to_ours("fc.weight") is None and torchvision_to_ours("bn1.num_batches_tracked") is None


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_a_torchvision_state_dict_loads_every_tensor(tmp_path: Path, suffix: str) -> None:
    torch.manual_seed(0)
    resnet = ResNet(_bottleneck_config())
    assert any(isinstance(m, FrozenBatchNorm2d) for m in resnet.modules())
    names = _torchvision_names(resnet)
    state = {name: torch.randn_like(resnet.state_dict()[ours]) for name, ours in names.items()}
    state["fc.weight"] = torch.randn(10, 64)  # the classifier is ignored
    state["bn1.num_batches_tracked"] = torch.tensor(5)
    path = tmp_path / f"resnet{suffix}"
    save_file(state, str(path)) if suffix == ".safetensors" else torch.save(state, path)
    fresh = ResNet(_bottleneck_config())
    assert load_torchvision_resnet(fresh, path) == len(names)
    for name, ours in names.items():
        assert torch.equal(fresh.state_dict()[ours], state[name]), name


def test_bad_weights_are_refused_with_the_file_and_key(tmp_path: Path) -> None:
    resnet = ResNet(_bottleneck_config())
    names = _torchvision_names(resnet)
    state = {name: torch.zeros_like(resnet.state_dict()[ours]) for name, ours in names.items()}
    wrong = dict(state, **{"layer1.0.conv1.weight": torch.zeros(3, 3, 1, 1)})
    save_file(wrong, str(tmp_path / "wrong.safetensors"))
    with pytest.raises(PretrainedWeightsError, match=r"wrong.safetensors: key layer1.0.conv1.weight has shape"):
        load_torchvision_resnet(resnet, tmp_path / "wrong.safetensors")
    partial = {k: v for k, v in state.items() if not k.startswith("layer4")}
    save_file(partial, str(tmp_path / "partial.safetensors"))
    with pytest.raises(PretrainedWeightsError, match="no weights for"):
        load_torchvision_resnet(resnet, tmp_path / "partial.safetensors")
    with pytest.raises(PretrainedWeightsError, match="backbone_norm='frozen_batch'"):
        load_torchvision_resnet(ResNet(dataclasses.replace(_bottleneck_config(), backbone_norm="group")),
                                tmp_path / "partial.safetensors")
