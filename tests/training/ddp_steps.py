"""A few `train_step`s on fixed clips, as one process or as one rank of several; writes the weights.

    python tests/training/ddp_steps.py EXTRACTED DATAROOT INIT OUT

Under a process group (RANK / WORLD_SIZE / MASTER_* in the environment, gloo) rank `r` trains on
clips `CLIPS[r*B:(r+1)*B]` with `B = len(CLIPS) / WORLD_SIZE` per step; alone, on all of them. Each
rank's last clip (the one whose last backward all-reduces) is a single frame, which has no track
queries and no BEV memory: the prior fusion and the memory weights get their gradients only in
the `no_sync` backward passes before it. Every query is kept as a track (`track_score` 0), so the
prior fusion runs from a clip's second frame on. Rank 0 writes OUT (safetensors weights).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

CLIPS = ((0, 1, 2, 3), (5,), (1, 3, 4), (4,))  # positions in the 6-frame tiny scene, per global slot
STEPS = 3


def main(extracted: Path, dataroot: Path, init: Path, out: Path) -> None:
    from histrackmap.model.checkpoint import load_checkpoint
    from histrackmap.training.data import SceneFrameCache, TrainingScene
    from histrackmap.training.parallel import FrameRunner, Parallel
    from histrackmap.training.schedule import TrainConfig, apply_stage, build_optimizer
    from histrackmap.training.training import train_step

    torch.set_num_threads(1)
    parallel = Parallel.from_environment("cpu")
    model, _ = load_checkpoint(init)
    config = TrainConfig.for_stage(3, steps=STEPS, warmup_steps=0, track_score=0.0)
    loss_config = apply_stage(model, 3, config.loss)
    optimizer = build_optimizer(model, config)
    runner = FrameRunner(model, parallel)
    cache = SceneFrameCache([TrainingScene.load(extracted / "tiny-0001")], dataroot, model.config)
    per_rank = len(CLIPS) // parallel.world_size
    slots = range(parallel.rank * per_rank, (parallel.rank + 1) * per_rank)
    for step in range(STEPS):
        clips = [cache.clip(0, CLIPS[slot]) for slot in slots]
        rngs = [np.random.default_rng([step, slot]) for slot in slots]
        train_step(model, optimizer, clips, loss_config, config, rngs, runner=runner)
    if parallel.is_main:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out))
    parallel.close()


if __name__ == "__main__":
    main(*(Path(arg) for arg in sys.argv[1:5]))
