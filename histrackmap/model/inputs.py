"""From a scene's `frames` table and its dataset root to the network's `FrameInputs`.

Per frame, every camera of `frames.cameras` (in table order) is read from
`<dataroot>/<image_path>` with cv2, resized to the config's image size, converted to RGB and
normalised (ImageNet mean / std). Its intrinsics (given for the table's `width` x `height`) are scaled
to the resized image, and `image_SE3_local = K @ inv(cam2ego) @ inv(ego2global) @ local2global`
maps the BEV (local) frame into it. The ego motion is
`local_t_SE3_local_prev = inv(local2global_t) @ local2global_{t-1}` (identity at the first frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import torch
from numpy.typing import NDArray

from data_specs.common import poses_to_numpy
from histrackmap.geometry.se3 import inverse_se3
from histrackmap.model.config import IMAGE_MEAN_RGB, IMAGE_STD_RGB, ModelConfig
from histrackmap.model.geometry import image_SE3_local_matrices
from histrackmap.model.model import EncodedFrame, FrameInputs


class ModelInputError(ValueError):
    """A frame cannot be fed to the network (missing image, no cameras); the message names it."""


@dataclass(frozen=True)
class SceneFrame:
    """One row of a frames table, as the network needs it."""

    scene_id: str
    frame_index: int
    dataset: str
    local2global: NDArray[np.float64]
    ego2global: NDArray[np.float64]
    cameras: list[dict]


def scene_frames(frames: pa.Table) -> list[SceneFrame]:
    """The rows of a one-scene frames table in frame order."""
    order = np.argsort(frames.column("frame_index").to_numpy(), kind="stable")
    frames = frames.take(pa.array(order))
    local2global = poses_to_numpy(frames.column("local2global"))
    ego2global = poses_to_numpy(frames.column("ego2global"))
    scene_ids = frames.column("scene_id").to_pylist()
    datasets = frames.column("dataset").to_pylist()
    indices = frames.column("frame_index").to_pylist()
    cameras = frames.column("cameras").to_pylist()
    return [SceneFrame(str(scene_ids[k]), int(indices[k]), str(datasets[k]), local2global[k], ego2global[k],
                       cameras[k] or [])
            for k in range(len(frames))]


@dataclass(frozen=True)
class FrameImages:
    """One frame's cameras decoded once (what a training cache or a data loader keeps)."""

    rgb: NDArray[np.uint8]  # (N_cam, H, W, 3) RGB at the config's image size (a pinned uint8 tensor from a loader)
    image_SE3_local: NDArray[np.float32]  # (N_cam, 4, 4) local frame -> resized-image pixels


def read_image_rgb(path: Path, config: ModelConfig, where: str) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB at the config's size."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ModelInputError(f"{where}: cannot read image {path}")
    resized = cv2.resize(image, (config.image_width, config.image_height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(resized[:, :, ::-1])


def read_image(path: Path, config: ModelConfig, where: str) -> NDArray[np.float32]:
    """(3, H, W) float32 normalised RGB at the config's size."""
    return normalize_images(read_image_rgb(path, config, where)[None]).numpy()[0]


def normalize_images(rgb: NDArray[np.uint8] | torch.Tensor, device: torch.device | None = None) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32, ImageNet mean / std (on `device`; the copy
    from a pinned tensor does not block)."""
    images = torch.as_tensor(rgb)
    if device is not None:
        images = images.to(device, non_blocking=True)
    images = images.permute(0, 3, 1, 2).float()
    mean = torch.tensor(IMAGE_MEAN_RGB, dtype=torch.float32, device=images.device)[None, :, None, None]
    std = torch.tensor(IMAGE_STD_RGB, dtype=torch.float32, device=images.device)[None, :, None, None]
    return ((images - mean) / std).contiguous()


def load_frame_images(frame: SceneFrame, dataroot: Path, config: ModelConfig) -> FrameImages:
    """Read, resize and project every camera of one frame."""
    where = f"scene {frame.scene_id} frame {frame.frame_index}"
    if not frame.cameras:
        raise ModelInputError(f"{where}: the frames table lists no cameras (the network needs images)")
    rgb = np.stack([read_image_rgb(Path(dataroot) / camera["image_path"], config, f"{where} camera {camera['name']}")
                    for camera in frame.cameras])
    intrinsics = np.stack([np.asarray(c["intrinsics"], dtype=np.float64).reshape(3, 3) for c in frame.cameras])
    cam2ego = np.stack([np.asarray(c["cam2ego"], dtype=np.float64).reshape(4, 4) for c in frame.cameras])
    sizes = np.array([[c["width"], c["height"]] for c in frame.cameras], dtype=np.float64)
    if (sizes <= 0).any():
        raise ModelInputError(f"{where}: a camera has a non-positive width / height in the frames table")
    scale = np.array([config.image_width, config.image_height], dtype=np.float64)[None] / sizes
    matrices = image_SE3_local_matrices(intrinsics, cam2ego, frame.ego2global, frame.local2global, scale)
    return FrameImages(rgb=rgb, image_SE3_local=np.asarray(matrices, dtype=np.float32))


def ego_motion(frame: SceneFrame, local2global_prev: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """`inv(local2global_t) @ local2global_{t-1}`; identity at a clip's or scene's first frame."""
    return ego_motion_between(frame.local2global, local2global_prev)


def ego_motion_between(local2global: NDArray[np.float64], local2global_prev: NDArray[np.float64] | None
                       ) -> NDArray[np.float64]:
    """`inv(local2global) @ local2global_prev` (previous local frame -> this one); identity without one."""
    if local2global_prev is None:
        return np.eye(4)
    return inverse_se3(np.asarray(local2global, dtype=np.float64)) @ np.asarray(local2global_prev, dtype=np.float64)


def inputs_from_images(images: FrameImages, motion: NDArray[np.float64], *, device: torch.device | None = None,
                       history_noise: NDArray[np.float64] | None = None,
                       track_noise: NDArray[np.float64] | None = None,
                       features: EncodedFrame | None = None) -> FrameInputs:
    """`FrameInputs` from decoded images; `*_noise` (4x4) perturb the history-map / track motion;
    `features`: the frame's encoder output computed beforehand (`model.encode` then skips the encoder)."""
    return FrameInputs(images=normalize_images(images.rgb, device),
                       image_SE3_local=torch.as_tensor(images.image_SE3_local, dtype=torch.float32, device=device),
                       local_t_SE3_local_prev=motion,
                       history_SE3=None if history_noise is None else motion @ history_noise,
                       track_SE3=None if track_noise is None else motion @ track_noise,
                       features=None if features is None else features.to(device))


def frame_inputs(frame: SceneFrame, dataroot: Path, config: ModelConfig,
                 local2global_prev: NDArray[np.float64] | None, *, device: torch.device | None = None,
                 history_noise: NDArray[np.float64] | None = None) -> FrameInputs:
    """The network's inputs for one frame (`history_noise`, if given, perturbs the history-map motion)."""
    return inputs_from_images(load_frame_images(frame, dataroot, config), ego_motion(frame, local2global_prev),
                              device=device, history_noise=history_noise)
