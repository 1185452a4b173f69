"""BEV encoder: shapes, camera visibility (a cell no camera sees gets no image content), BEV memory."""

from __future__ import annotations

import numpy as np
import torch

from histrackmap.geometry.se3 import se2_matrix
from histrackmap.model.backbone import ImageBackbone
from histrackmap.model.bev_encoder import BevEncoder, BevSegHead
from histrackmap.model.config import ModelConfig
from histrackmap.model.geometry import bev_cell_centres, warp_bev


def test_bev_shape_and_seg_head(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    backbone, encoder = ImageBackbone(config), BevEncoder(config)
    pv = backbone(torch.randn(2, 3, config.image_height, config.image_width))
    bev = encoder(pv, make_cameras(2), (config.image_height, config.image_width))
    assert bev.shape == (config.bev_channels, 10, 20)
    assert BevSegHead(config)(bev).shape == (3, 20, 40)


def test_only_cells_a_camera_sees_depend_on_its_image(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    backbone, encoder = ImageBackbone(config).eval(), BevEncoder(config).eval()
    front = make_cameras(1)  # one camera looking along +x, 90 degree field of view
    hw = (config.image_height, config.image_width)
    with torch.no_grad():
        images = torch.randn(1, 3, *hw)
        first = encoder(backbone(images), front, hw)
        second = encoder(backbone(images + torch.randn_like(images)), front, hw)
    changed = (first - second).abs().amax(dim=0) > 1e-6  # (H, W)
    centres = bev_cell_centres(config.grid)
    behind = centres[..., 0] < 0.0
    assert not changed[behind].any()  # no pillar behind the camera projects into it
    ahead = (centres[..., 0] > 5.0) & (centres[..., 1].abs() < centres[..., 0] * 0.5)
    assert changed[ahead].all()


def test_bev_memory_is_warped_and_used(config: ModelConfig, make_cameras) -> None:
    torch.manual_seed(0)
    backbone, encoder = ImageBackbone(config).eval(), BevEncoder(config).eval()
    hw = (config.image_height, config.image_width)
    with torch.no_grad():
        pv = backbone(torch.randn(2, 3, *hw))
        without = encoder(pv, make_cameras(2), hw)
        memory, valid = warp_bev(torch.randn_like(without), np.linalg.inv(se2_matrix(0.0, 3.0, 0.0)), config.roi)
        with_memory = encoder(pv, make_cameras(2), hw, memory, valid)
    assert not torch.allclose(without, with_memory)
    assert valid[0, :, -1].eq(0).all() and valid[0, :, :-1].eq(1).all()
