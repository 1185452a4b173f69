"""`keep_best`: a stage ends with the weights of its best validation score (issue 25, item 4; its
score the mean of `TrainConfig.keep_best_metrics`)."""

from __future__ import annotations

import pytest
import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.training.schedule import TrainConfig
from histrackmap.training.training import BestWeights, validation_score


def _set_all(model: HisTrackMap, value: float) -> None:
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(value)


def test_the_best_validation_weights_come_back_and_ties_keep_the_earlier_step() -> None:
    """Validations at steps 100 (mAP 0.2, weights 1), 200 (0.3, weights 2), 300 (0.3, weights 3),
    400 (0.1, weights 4): step 200's weights are restored at step 400 (300 only ties it)."""
    model = HisTrackMap(ModelConfig.tiny())
    best = BestWeights()
    for step, score, value in ((100, 0.2, 1.0), (200, 0.3, 2.0), (300, 0.3, 3.0), (400, 0.1, 4.0)):
        _set_all(model, value)
        best.offer(model, step, score)
    assert best.restore(model, 400) == 200
    assert all(bool((p == 2.0).all()) for p in model.parameters())


def test_the_last_step_being_best_leaves_the_weights_alone() -> None:
    model = HisTrackMap(ModelConfig.tiny())
    best = BestWeights()
    _set_all(model, 1.0)
    best.offer(model, 100, 0.1)
    _set_all(model, 5.0)
    best.offer(model, 200, 0.4)
    assert best.restore(model, 200) == 200
    assert all(bool((p == 5.0).all()) for p in model.parameters())
    assert BestWeights().restore(model, 300) == 300  # nothing validated: nothing to restore


def test_the_score_is_the_mean_of_the_named_metrics() -> None:
    """A validation of mAP 0.40, C-mAP 0.05, G-mAP 0.09 scores 0.40 on mAP alone and (0.40 + 0.05 + 0.09) / 3
    = 0.18 on all three: a later point of mAP 0.37, C-mAP 0.17, G-mAP 0.20 (mean 0.2467) beats it there."""
    early = {"step": 1800, "mAP": 0.40, "CmAP": 0.05, "GmAP": 0.09, "val_seconds": 60.0}
    late = {"step": 3000, "mAP": 0.37, "CmAP": 0.17, "GmAP": 0.20}
    assert validation_score(early, ("mAP",)) == pytest.approx(0.40)
    assert validation_score(early, ("mAP", "CmAP", "GmAP")) == pytest.approx(0.18)
    assert validation_score(late, ("mAP", "CmAP", "GmAP")) == pytest.approx(0.74 / 3)
    assert validation_score(late, ("mAP",)) < validation_score(early, ("mAP",))


def test_a_metric_the_validation_did_not_measure_is_refused() -> None:
    with pytest.raises(ValueError, match="measured no GmAP"):
        validation_score({"mAP": 0.3, "CmAP": 0.1}, ("mAP", "GmAP"))
    with pytest.raises(ValueError, match="keep_best_metrics"):
        TrainConfig(keep_best_metrics=("mAP", "recall"))
    with pytest.raises(ValueError, match="keep_best_metrics"):
        TrainConfig(keep_best_metrics=())
