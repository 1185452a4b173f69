"""Predictors behind the `predict` stage: a scene's frames in, its predictions out (base.Predictor).

- `replay`: predictions read from another model's file (MapTracker / StreamMapNet / MapTR JSON, our
  Parquet), tracked by the history-map tracker where the file has no track ids;
- `simulate`: a seeded perception simulator built from the ground truth (tests and benchmarks only).
The network predictor (`histrackmap`) lives with the model.
"""

from histrackmap.predictors.base import Predictor, PredictorError, check_scene_predictions, scene_of

__all__ = ["Predictor", "PredictorError", "check_scene_predictions", "scene_of"]
