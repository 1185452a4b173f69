"""Data-parallel training: one process per device (launched by `torchrun`), DistributedDataParallel.

`Parallel.from_environment()` joins the process group `torchrun` describes (`RANK`, `WORLD_SIZE`,
`LOCAL_RANK`, `MASTER_ADDR` / `MASTER_PORT`): gloo on CPU, NCCL on CUDA (each process on
`cuda:<LOCAL_RANK>`). Without those variables it is one process and nothing is distributed.

The network runs frame by frame and each frame is back-propagated as soon as its loss is known (its
graph is independent of the other frames': track queries and BEV memory are detached), so a step is
many backward passes on every rank. `FrameRunner` calls the network through a `FrameStep` module
wrapped in `DistributedDataParallel` (`find_unused_parameters`: which parameters a frame uses varies
— the prior fusion needs tracks, the backbone trains on chosen frames only): every frame but the
step's last one runs under `no_sync()`, so gradients accumulate locally, and the last backward
all-reduces them once per step — the mean over ranks, as one process averages its clips. A
parameter no rank used keeps no gradient (as in one process); one used by some rank gets the mean.
`--precision bf16` runs each frame's forward under `torch.autocast` (bf16; no gradient scaler is
needed for bf16); losses, matching and the track state stay in float32.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from histrackmap.model.devices import resolve_device
from histrackmap.model.model import FrameInputs, FrameOutput, HisTrackMap, TrackState
from histrackmap.training.schedule import PRECISIONS

log = logging.getLogger(__name__)

# validation runs on rank 0 while the others wait: allow a long one before the group gives up
PROCESS_GROUP_TIMEOUT = datetime.timedelta(hours=2)


@dataclass(frozen=True)
class Parallel:
    """This process's place among the training processes."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None  # None: one process, no process group

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_environment(cls, device: str = "cpu") -> "Parallel":
        """The process group `torchrun` set up the environment for, or one process. `device`:
        "cpu" or "cuda" (each process takes `cuda:<LOCAL_RANK>`), or a full device name alone."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        torch_device = resolve_device(device)
        if torch_device.type == "cuda":
            if torch_device.index is None:
                torch_device = torch.device("cuda", local_rank if world_size > 1 else 0)
            torch.cuda.set_device(torch_device)
        if world_size <= 1:
            return cls(device=torch_device)
        import torch.distributed as dist

        backend = "nccl" if torch_device.type == "cuda" else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend, timeout=PROCESS_GROUP_TIMEOUT,
                                    device_id=torch_device if torch_device.type == "cuda" else None)
        return cls(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank, device=torch_device,
                   backend=backend)

    def all_gather(self, value: Any) -> list[Any]:
        """`value` of every rank, in rank order (picklable values; a collective: every rank calls it)."""
        if not self.distributed:
            return [value]
        import torch.distributed as dist

        gathered: list[Any] = [None] * self.world_size
        dist.all_gather_object(gathered, value)
        return gathered

    def mean(self, parts: dict[str, float]) -> dict[str, float]:
        """Per-key mean over the ranks of a step's loss parts (what the log and the curve show)."""
        if not self.distributed:
            return parts
        every = self.all_gather(parts)
        keys = sorted({key for one in every for key in one})
        return {key: sum(one.get(key, 0.0) for one in every) / len(every) for key in keys}

    def barrier(self) -> None:
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def close(self) -> None:
        if self.distributed:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


class FrameStep(nn.Module):
    """One training frame's forward as a module call (what DistributedDataParallel wraps).
    `bev_only`: stage 1, `(seg logits, F_bev)`; else the network's `FrameOutput`."""

    def __init__(self, model: HisTrackMap) -> None:
        super().__init__()
        self.model = model

    def forward(self, inputs: FrameInputs, state: TrackState, *, bev_only: bool, with_seg: bool,
                backbone_grad: bool) -> FrameOutput | tuple[Tensor, Tensor]:
        if bev_only:
            _, bev = self.model.encode(inputs, state, backbone_grad=backbone_grad)
            return self.model.seg_head(bev).float(), bev.float()
        return self.model.run_frame(inputs, state, with_seg=with_seg, backbone_grad=backbone_grad)


class FrameRunner:
    """How the training loop calls the network on a frame: directly in one process, through
    DistributedDataParallel in several; under autocast for `precision` "bf16"."""

    def __init__(self, model: HisTrackMap, parallel: Parallel | None = None, *, precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.model = model
        self.parallel = parallel or Parallel()
        self.precision = precision
        self.step = FrameStep(model)
        self.ddp: nn.Module | None = None
        if self.parallel.distributed:
            from torch.nn.parallel import DistributedDataParallel

            device = self.parallel.device
            # construction broadcasts rank 0's parameters and buffers; buffers never change after that
            self.ddp = DistributedDataParallel(self.step, device_ids=[device.index] if device.type == "cuda" else None,
                                               find_unused_parameters=True, forward_sync_buffers=False)

    @property
    def distributed(self) -> bool:
        return self.ddp is not None

    @contextlib.contextmanager
    def frame(self, *, sync: bool) -> Iterator[None]:
        """Around one frame's forward and backward: gradients are all-reduced only when `sync`."""
        if self.ddp is None or sync:
            yield
            return
        with self.ddp.no_sync():
            yield

    def __call__(self, inputs: FrameInputs, state: TrackState, *, bev_only: bool, with_seg: bool,
                 backbone_grad: bool) -> FrameOutput | tuple[Tensor, Tensor]:
        module = self.ddp if self.ddp is not None else self.step
        device_type = next(self.model.parameters()).device.type
        with torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            return module(inputs, state, bev_only=bev_only, with_seg=with_seg, backbone_grad=backbone_grad)


def rng_state(device: torch.device) -> dict[str, Tensor]:
    """This process's torch generators: CPU and, on a GPU, its CUDA device's."""
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def rank_seed(seed: int, rank: int) -> int:
    """The torch seed of `rank`: one per rank (dropout differs per rank); rank 0 keeps `seed`."""
    if rank == 0:
        return seed
    import numpy as np

    return int(np.random.SeedSequence([seed, rank]).generate_state(1, dtype=np.uint64)[0]) >> 1


__all__ = ["FrameRunner", "FrameStep", "Parallel", "rank_seed", "rng_state"]
