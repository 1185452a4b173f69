"""Predictors behind the `predict` stage: a scene's frames in, its predictions out (base.Predictor).

- `replay`: predictions read from another model's file (MapTracker / StreamMapNet JSON, MapTracker's
  pos_predictions.pkl, MapTR / MapTRv2 JSON, our Parquet; `replay_formats`), and written in those
  layouts (`replay_writers`);
- `track_ids`: how predictions without track ids get them (MapTracker's derivation or the
  history-map tracker; a source's own ids win);
- `simulate`: a seeded perception simulator built from the ground truth (tests and benchmarks only).
The network predictor (`histrackmap`) lives with the model.
"""

from histrackmap.predictors.base import Predictor, PredictorError, check_scene_predictions, scene_of

__all__ = ["Predictor", "PredictorError", "check_scene_predictions", "scene_of"]
