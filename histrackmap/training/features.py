"""Encoder outputs computed once per frame: a frozen encoder's cache (training stage 2) and the
oracle BEV (the decoder's ceiling).

Stage 2 trains the decoder and the prior fusion on a frozen BEV (MapTracker). The frozen encoder's
output depends only on the frame and its BEV memory, so `encode_frames` runs it once over every
scene in frame order (each frame's memory is the previous frame's `F_bev`, as at inference) and
keeps `(pv0, F_bev)` per frame; a stage-2 step then costs the decoder only and can take MapTracker's
batch of 6 clips. The one difference from running the encoder inside each clip: a clip skips frames
(5 of a 10-frame window), and the encoder would fuse the memory of the clip's previous frame; the
cache fuses the scene's previous frame, which is what the network sees at inference. A clip of
consecutive frames from a scene's start sees exactly the uncached features (tested).

`oracle_features` is the BEV a perfect encoder could give: the frame's GT segmentation raster
(`targets.seg`, max-pooled to the BEV grid) in the first 3 channels, zeros elsewhere and in `pv0`.
The decoder trained on it bounds what any encoder lets the decoder reach (`benchmarks/ceilings.py`).
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F

from histrackmap.training.data import ClipFrame, FrameKey, SceneFrameCache
from histrackmap.model.inputs import ego_motion_between, inputs_from_images
from histrackmap.model.model import EncodedFrame, HisTrackMap, TrackState
from histrackmap.types import NUM_CLASSES

log = logging.getLogger(__name__)

ORACLE_SCALE = 1.0  # value of a GT-covered BEV cell in the oracle raster channels


@torch.no_grad()
def encode_frames(model: HisTrackMap, cache: SceneFrameCache, *, device: torch.device | None = None
                  ) -> dict[FrameKey, EncodedFrame]:
    """`(pv0, F_bev)` of every frame of `cache`, scene by scene in frame order with the BEV memory of
    the scene's previous frame (the encoder in eval mode, on CPU tensors)."""
    was_training = model.training
    model.eval()
    features: dict[FrameKey, EncodedFrame] = {}
    try:
        for scene_index, scene in enumerate(cache.scenes):
            state = TrackState.empty(model.config, device=device)
            previous = None
            for position in range(len(scene.frames)):
                frame = cache.frame(scene_index, position)
                inputs = inputs_from_images(frame.images, ego_motion_between(frame.local2global, previous),
                                            device=device)
                pv, bev = model.encode(inputs, state, backbone_grad=False)
                features[(scene_index, position)] = EncodedFrame(pv[0].detach().cpu(), bev.detach().cpu())
                state = state.with_memory(bev)
                previous = frame.local2global
            log.info("encoded scene %s: %d frames", scene.scene_id, len(scene.frames))
    finally:
        model.train(was_training)
    return features


def oracle_features(model: HisTrackMap, frame: ClipFrame) -> EncodedFrame:
    """The GT raster of `frame` as its BEV (first 3 channels), zero PV features."""
    config = model.config
    seg = frame.targets.seg  # (3, 2H, 2W) at twice the BEV resolution
    height, width = config.bev_shape
    pooled = F.adaptive_max_pool2d(seg[None], (height, width))[0] * ORACLE_SCALE
    bev = torch.zeros(config.bev_channels, height, width)
    bev[:NUM_CLASSES] = pooled
    cameras = frame.images.rgb.shape[0]
    pv0 = torch.zeros(cameras, config.fpn_channels, config.image_height // 8, config.image_width // 8)
    return EncodedFrame(pv0, bev)


def oracle_frames(model: HisTrackMap, cache: SceneFrameCache) -> dict[FrameKey, EncodedFrame]:
    """`oracle_features` of every frame of `cache`."""
    return {key: oracle_features(model, cache.frame(*key)) for key in cache.keys()}


__all__ = ["ORACLE_SCALE", "encode_frames", "oracle_features", "oracle_frames"]
