"""Training of the HisTrackMap network (`histrackmap.model`): data, clips, losses, the loop.

- `data` / `loader`: extracted scenes, clip sampling, epochs, `DataLoader` workers;
- `targets`, `matcher`, `losses`: per-frame targets, Hungarian matching, MapTracker's loss;
- `track_queries`: which queries become next frame's track queries in training;
- `schedule`: `TrainConfig`, the three stages, parameter groups, learning rate;
- `features`: encoder outputs computed once per frame (stage 2's frozen encoder, the oracle BEV);
- `parallel`: data-parallel training under `torchrun`;
- `training`: the loop; `validation`: scoring held-out scenes with the project's metrics;
- `train`: the command line (`python -m histrackmap.training.train --help`).
Import the submodules directly (this package imports nothing heavy on its own).
"""
