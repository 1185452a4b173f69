"""Predictors behind the `predict` stage: a scene's frames in, its predictions out (base.Predictor).

- `replay`: predictions read from another model's file (MapTracker / StreamMapNet JSON, MapTracker's
  pos_predictions.pkl, MapTR / MapTRv2 JSON, our Parquet; `replay_formats`), and written in those
  layouts (`replay_writers`);
- `simulate`: a seeded perception simulator built from the ground truth (tests and benchmarks only).
The network predictor (`histrackmap`, `histrackmap.model.predictor.NetworkPredictor`) lives with the
model. How predictions without track ids get them is `histrackmap.metrics.track_ids.resolve_track_ids`
(the `predict` stage calls it after the predictor).
"""

from histrackmap.predictors.base import (Predictor, PredictorError, SceneInputs, ScenePredictions,
                                         check_scene_predictions, scene_of)

__all__ = ["Predictor", "PredictorError", "SceneInputs", "ScenePredictions", "check_scene_predictions", "scene_of"]
