"""One ROI per run (docs/pipeline.md, "One ROI per run"): a RunPlan whose configs disagree on the ROI
is refused naming each config's ROI; the CLI sets it once (`--roi`) and every config takes it."""

from __future__ import annotations

import dataclasses

import pytest

from histrackmap.datasets.base import ExtractConfig
from histrackmap.geometry.raster import BevGrid
from histrackmap.metrics import MetricsConfig
from histrackmap.predictors.simulate import SimulateConfig
from histrackmap.tracking import TrackerConfig
from histrackmap.types import ROI_60X30, ROI_100X50
from pipelines.plan import RunPlan
from pipelines.stages.city import city_stage_config
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.gt_tracks import GtTracksConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.report import ReportConfig

DATASETS = (DatasetRef("nuscenes", "/data/nuscenes", "mini_val"),)


def _plan(roi=ROI_100X50, **changes) -> RunPlan:
    """A simulate run with every config on `roi`, then `changes` applied."""
    fields = dict(
        datasets=DATASETS, extract=ExtractConfig(roi=roi),
        predict=PredictConfig(predictor="simulate", simulate=SimulateConfig(roi=roi),
                              tracker=TrackerConfig(grid=BevGrid.for_roi(roi)), roi=roi),
        merge=MergeStageConfig(), evaluate=EvaluateConfig(metrics=MetricsConfig(roi=roi)),
        report=ReportConfig(predictor="simulate", splits=(("nuscenes", "mini_val"),)), city=city_stage_config(roi))
    fields.update(changes)
    return RunPlan(**fields)


def test_a_plan_on_one_roi_names_it_everywhere():
    plan = _plan()
    assert plan.roi == ROI_100X50
    assert set(plan.rois()) == {"extract", "gt_tracks", "predict", "predict.simulate", "predict.tracker",
                                    "evaluate", "city", "city.metrics"}
    assert {roi.name for roi in plan.rois().values()} == {"100x50"}


def test_evaluate_on_another_roi_is_refused_naming_both():
    with pytest.raises(ValueError, match=r"disagree: extract 100x50, gt_tracks 100x50, .*evaluate 60x30"):
        _plan(evaluate=EvaluateConfig(metrics=MetricsConfig(roi=ROI_60X30)))


@pytest.mark.parametrize("where, change", [
    ("gt_tracks 60x30", dict(gt_tracks=GtTracksConfig(roi=ROI_60X30))),
    ("predict.tracker 60x30", dict(predict=PredictConfig(predictor="simulate", simulate=SimulateConfig(roi=ROI_100X50),
                                                          tracker=TrackerConfig(), roi=ROI_100X50))),
    ("predict.simulate 60x30", dict(predict=PredictConfig(predictor="simulate", simulate=SimulateConfig(),
                                                           roi=ROI_100X50))),
    ("city 60x30", dict(city=city_stage_config(ROI_60X30))),
])
def test_each_config_that_holds_an_roi_is_checked(where, change):
    with pytest.raises(ValueError, match=rf"a run has one ROI, .*{where.replace('.', '[.]')}"):
        _plan(**change)


def test_a_per_dataset_predict_config_is_checked_too():
    other = PredictConfig(predictor="simulate", simulate=SimulateConfig(roi=ROI_60X30), roi=ROI_60X30)
    with pytest.raises(ValueError, match=r"predict\[av2\] 60x30, predict\[av2\]\.simulate 60x30"):
        _plan(predict_by_dataset=(("av2", other),))


def test_the_extract_command_plan_without_predict_is_one_roi():
    plan = RunPlan(datasets=DATASETS, extract=ExtractConfig(roi=ROI_100X50))
    assert plan.rois() == {"extract": ROI_100X50, "gt_tracks": ROI_100X50}  # gt_tracks takes extract's ROI
    with pytest.raises(ValueError, match="gt_tracks 60x30"):
        dataclasses.replace(plan, gt_tracks=GtTracksConfig())
