"""The HisTrackMap network (docs/model.md, paper Sec. 3) in PyTorch, with its training and predictor.

- `config.ModelConfig` (`tiny()` for 2 CPU cores, `paper()` for the published sizes);
- `model.HisTrackMap`: per-frame forward with the track state (history maps, track queries);
- `checkpoint`: safetensors weights + JSON sidecar, never unpickled;
- `train`: clip-based training (`python -m histrackmap.model.train --help`);
- `predictor.predict_scene`: the `histrackmap` predictor of the `predict` stage.
Import the submodules directly (this package imports nothing heavy on its own).
"""
