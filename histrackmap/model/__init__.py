"""The HisTrackMap network (docs/model.md, paper Sec. 3) in PyTorch, its inference and checkpoints.

- `config.ModelConfig` (`tiny()` for 2 CPU cores, `paper()` for the published sizes);
- `model.HisTrackMap`: per-frame forward with the track state (history maps, track queries);
- `checkpoint`: safetensors weights + JSON sidecar, never unpickled;
- `predictor.predict_scene`: the `histrackmap` predictor of the `predict` stage.
Training lives in `histrackmap.training` (which imports this package; this package never imports it).
Import the submodules directly (this package imports nothing heavy on its own).
"""
