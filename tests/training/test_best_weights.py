"""`keep_best`: a stage ends with the weights of its best validation mAP (issue 25, item 4)."""

from __future__ import annotations

import torch

from histrackmap.model.config import ModelConfig
from histrackmap.model.model import HisTrackMap
from histrackmap.training.training import BestWeights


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
