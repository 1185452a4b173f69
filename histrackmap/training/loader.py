"""Which clips a training step sees, for any number of processes, and their decoding in
`torch.utils.data.DataLoader` workers.

**Epochs** (how the paper and MapTracker state schedules): an epoch is one pass over the training
frames — samples per epoch = the number of frames, as MapTracker's dataset length — each frame
once the first frame of a clip (`data.clip_from`: it plus `clip_frames - 1` others of the
`clip_span` frames from it; near a scene's end the window is cut and the clip shorter). Epoch `e`
visits the frames in the order of a permutation drawn from `(seed, e)`. The global batch is
`world_size x clips_per_step` clips per optimiser step; the sample of global index
`g = step x global_batch + slot` is the `g mod N`-th frame of epoch `g div N` (N frames), and its
clip's other frames and its pose noise come from generators seeded by `(seed, g)`. So which clips a
step trains on depends on the step and the global batch only, never on the number of processes it
is split over (rank `r` takes slots `r x clips_per_step ...`) nor on whether a run was resumed:
`ClipSampler` needs no state to be saved.

**Loading**: `ClipDataset[key]` decodes a clip's frames (images read and resized, targets built) with
a `SceneFrameCache`; `clip_loader` runs it in `workers` DataLoader processes with prefetch, one batch
per step, images in pinned memory when the network is on a GPU. With 0 workers it decodes in the
training process (what the synchronous path does: `step_clips`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from histrackmap.training.data import ClipFrame, SceneFrameCache, clip_from
from histrackmap.model.inputs import FrameImages
from histrackmap.training.schedule import TrainConfig

SAMPLER_VERSION = 1  # which clips a step sees (recorded by the train stage: a re-run can tell)
_POSITIONS_STREAM = 1  # (seed, stream, sample) seeds the clip's other frames ...
_NOISE_STREAM = 2  # ... and its training pose noise


@dataclass(frozen=True)
class EpochPlan:
    """Epoch bookkeeping of a run: samples per epoch (training frames) and the global batch."""

    samples_per_epoch: int
    global_batch: int  # clips per optimiser step over every process

    def __post_init__(self) -> None:
        if self.samples_per_epoch < 1 or self.global_batch < 1:
            raise ValueError(f"EpochPlan needs samples_per_epoch >= 1 and global_batch >= 1, got "
                             f"{self.samples_per_epoch} / {self.global_batch}")

    @classmethod
    def of(cls, scene_lengths: Sequence[int], clips_per_step: int, world_size: int = 1) -> "EpochPlan":
        """The plan of training scenes of `scene_lengths` frames: an epoch is every frame once as a
        clip's first frame; the global batch is `world_size x clips_per_step` clips."""
        return cls(int(np.sum(np.asarray(scene_lengths, dtype=np.int64))), world_size * clips_per_step)

    @property
    def steps_per_epoch(self) -> float:
        return self.samples_per_epoch / self.global_batch

    def epoch(self, step: int) -> float:
        """Epochs done after `step` optimiser steps."""
        return step * self.global_batch / self.samples_per_epoch

    def steps_for(self, epochs: float) -> int:
        """Optimiser steps of `epochs` epochs (rounded up)."""
        if epochs <= 0:
            raise ValueError(f"epochs must be > 0, got {epochs}")
        return max(1, math.ceil(epochs * self.samples_per_epoch / self.global_batch - 1e-9))

    def to_json(self, steps: int) -> dict[str, float | int]:
        return {"samples_per_epoch": self.samples_per_epoch, "global_batch": self.global_batch,
                "steps_per_epoch": round(self.steps_per_epoch, 4), "epochs": round(self.epoch(steps), 4)}


@dataclass(frozen=True)
class ClipKey:
    """One clip of one step: its global sample index, which scene and which of its frames."""

    step: int
    slot: int  # position in the global batch
    sample: int  # step x global_batch + slot
    scene_index: int
    positions: tuple[int, ...]


def noise_rng(seed: int, sample: int) -> np.random.Generator:
    """The generator of the training pose noise of global sample `sample`."""
    return np.random.default_rng([seed, _NOISE_STREAM, sample])


class ClipSampler(Sampler[ClipKey]):
    """The clips of one process (rank) from `start_step` on: per step, its `clips_per_step` slots
    of the global batch (a distributed sampler over epochs of clips; see the module docstring)."""

    def __init__(self, scene_lengths: Sequence[int], config: TrainConfig, *, rank: int = 0, world_size: int = 1,
                 start_step: int = 0) -> None:
        lengths = np.asarray(scene_lengths, dtype=np.int64)
        if len(lengths) == 0 or (lengths < 1).any():
            raise ValueError("ClipSampler needs at least one scene and every scene with frames")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside a world of {world_size} process(es)")
        self.lengths = lengths
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.config = config
        self.rank, self.world_size, self.start_step = rank, world_size, start_step
        self.plan = EpochPlan.of(lengths, config.clips_per_step, world_size)
        self._orders: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return max(0, self.config.steps - self.start_step) * self.config.clips_per_step

    def __iter__(self) -> Iterator[ClipKey]:
        for step in range(self.start_step, self.config.steps):
            yield from self.step_keys(step)

    def step_keys(self, step: int) -> list[ClipKey]:
        first = self.rank * self.config.clips_per_step
        return [self.key(step, slot) for slot in range(first, first + self.config.clips_per_step)]

    def key(self, step: int, slot: int) -> ClipKey:
        sample = step * self.plan.global_batch + slot
        epoch, index = divmod(sample, self.plan.samples_per_epoch)
        frame = int(self._order(epoch)[index])
        scene_index = int(np.searchsorted(self.starts, frame, side="right") - 1)
        start = frame - int(self.starts[scene_index])
        rng = np.random.default_rng([self.config.seed, _POSITIONS_STREAM, sample])
        positions = clip_from(start, int(self.lengths[scene_index]), rng, self.config.clip_frames,
                              self.config.clip_span)
        return ClipKey(step=step, slot=slot, sample=sample, scene_index=scene_index, positions=tuple(positions))

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            if len(self._orders) >= 2:
                self._orders.pop(min(self._orders))
            self._orders[epoch] = np.random.default_rng([self.config.seed, epoch]).permutation(
                self.plan.samples_per_epoch)
        return self._orders[epoch]


@dataclass(frozen=True)
class TrainingClip:
    """A decoded clip with its key (a DataLoader item)."""

    key: ClipKey
    frames: list[ClipFrame]

    def pin_memory(self) -> "TrainingClip":
        """The same clip with its images in page-locked memory (DataLoader's `pin_memory`)."""
        frames = [dataclasses.replace(frame, images=FrameImages(rgb=torch.as_tensor(frame.images.rgb).pin_memory(),
                                                                image_SE3_local=frame.images.image_SE3_local))
                  for frame in self.frames]
        return TrainingClip(self.key, frames)


class ClipDataset(Dataset):
    """Clips by `ClipKey`: the frames decoded by the cache (in the process that asks)."""

    def __init__(self, cache: SceneFrameCache) -> None:
        self.cache = cache

    def __getitem__(self, key: ClipKey) -> TrainingClip:  # type: ignore[override]
        return TrainingClip(key, self.cache.clip(key.scene_index, key.positions))


def step_clips(cache: SceneFrameCache, sampler: ClipSampler, step: int) -> list[TrainingClip]:
    """The synchronous path: this process's clips of `step`, decoded here."""
    dataset = ClipDataset(cache)
    return [dataset[key] for key in sampler.step_keys(step)]


def _one_thread(worker_id: int) -> None:
    """A loader worker decodes with one thread (torch is set so by DataLoader; cv2 here)."""
    import cv2

    cv2.setNumThreads(1)


def _as_list(batch: list[TrainingClip]) -> list[TrainingClip]:
    return list(batch)


def clip_loader(cache: SceneFrameCache, sampler: ClipSampler, *, workers: int = 0, prefetch: int = 2,
                pin_memory: bool = False) -> DataLoader:
    """One batch (the list of this process's clips) per step, decoded by `workers` processes that
    keep `prefetch` batches each ready. The loader draws nothing from torch's global generator."""
    if workers < 0:
        raise ValueError(f"loader workers must be >= 0, got {workers}")
    options = {"num_workers": workers, "worker_init_fn": _one_thread, "prefetch_factor": prefetch,
               "persistent_workers": False} if workers else {}
    return DataLoader(ClipDataset(cache), batch_size=sampler.config.clips_per_step, sampler=sampler,
                      collate_fn=_as_list, pin_memory=pin_memory, generator=torch.Generator().manual_seed(0),
                      **options)


__all__ = ["ClipDataset", "ClipKey", "ClipSampler", "EpochPlan", "SAMPLER_VERSION", "TrainingClip", "clip_loader", "noise_rng",
           "step_clips"]
