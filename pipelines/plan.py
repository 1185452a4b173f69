"""What a run depends on (`RunPlan`: datasets, each stage's config, the scenes, what is forced, the
predict tasks' worker resources) and the project modules its tasks may import."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from histrackmap.datasets.base import ExtractConfig
from histrackmap.types import Roi
from pipelines.codedigest import module_closure
from pipelines.registry import Kind, forced_closure, names
from pipelines.stages.common import DatasetRef
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.gt_tracks import GtTracksConfig
from pipelines.stages.merge import MergeStageConfig
from pipelines.stages.predict import PredictConfig
from pipelines.stages.render import RenderConfig

if TYPE_CHECKING:  # the report and city stages import the whole report and city code
    from pipelines.stages.city import CityStageConfig
    from pipelines.stages.report import ReportConfig

SCENE_STAGES = tuple(name for name in names(Kind.SCENE) if name != "gap")
"""The per-scene stages of a build without city maps (with them, `gap` too)."""


@dataclass(frozen=True)
class RunPlan:
    """Everything a run depends on. `predict` None: stop after `gt_tracks` (the extract command);
    `track_gt` False: stop after `extract`."""

    datasets: tuple[DatasetRef, ...]
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    gt_tracks: GtTracksConfig | None = None  # None: GtTracksConfig(roi=extract.roi)
    track_gt: bool = True
    predict: PredictConfig | None = None
    predict_by_dataset: tuple[tuple[str, PredictConfig], ...] = ()  # overrides `predict` for these datasets
    merge: MergeStageConfig | None = None
    evaluate: EvaluateConfig | None = None
    render: RenderConfig = field(default_factory=RenderConfig)
    report: ReportConfig | None = None
    city: CityStageConfig | None = None  # one city map per location (None: none)
    scenes: tuple[str, ...] = ()  # only these scene ids (every scene when empty)
    force: frozenset[str] = frozenset()  # as given; `forced` adds what is downstream
    # Dask worker resources every predict task needs, e.g. (("GPU", 1.0),): predict runs only on the
    # workers started with them (`dask worker --resources GPU=1`); the others extract, merge, evaluate
    predict_resources: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.datasets:
            raise ValueError("a run needs at least one dataset")
        kinds = [d.dataset for d in self.datasets]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"one dataset of each kind per run, got {', '.join(kinds)}")
        if self.predict is not None and not self.track_gt:
            raise ValueError("predictions are scored against GT tracks: track_gt must be on")
        wanted = (self.predict, self.merge, self.evaluate, self.report)
        if any(w is not None for w in wanted) and not all(w is not None for w in wanted):
            raise ValueError("predict, merge, evaluate and report go together (all set or none)")
        forced_closure(self.force)  # unknown stage names fail here
        if self.city is not None and self.merge is None:
            raise ValueError("city maps fuse the scenes' merged maps: predict, merge, evaluate and report must be set")
        if any(not name or amount <= 0 for name, amount in self.predict_resources):
            raise ValueError(f"predict resources need a name and an amount > 0, got {self.predict_resources}")
        rois = self.rois()  # one ROI per run (docs/pipeline.md): configs that disagree fail here
        if len({(roi.x_extent_m, roi.y_extent_m) for roi in rois.values()}) > 1:
            held = ", ".join(f"{where} {roi.name}" for where, roi in rois.items())
            raise ValueError(f"a run has one ROI, but its configs disagree: {held} (set it once, with --roi)")

    @property
    def roi(self) -> Roi:
        """The run's ROI (the extract config's; every other config holds the same)."""
        return self.extract.roi

    def rois(self) -> dict[str, Roi]:
        """Every ROI the configs hold, by where it is held (e.g. "predict[av2].tracker")."""
        rois: dict[str, Roi] = {"extract": self.extract.roi, "gt_tracks": self.gt_tracks_config.roi}
        predicts = [("predict", self.predict), *((f"predict[{d}]", c) for d, c in self.predict_by_dataset)]
        for where, predict in predicts:
            if predict is None:
                continue
            rois[where] = predict.roi
            if predict.simulate is not None:
                rois[f"{where}.simulate"] = predict.simulate.roi
            if predict.tracker is not None:
                rois[f"{where}.tracker"] = predict.tracker.grid.roi
        if self.evaluate is not None:
            rois["evaluate"] = self.evaluate.metrics.roi
        if self.city is not None:
            rois["city"] = self.city.city.roi
            rois["city.metrics"] = self.city.metrics.roi
        return rois

    @property
    def forced(self) -> frozenset[str]:
        return forced_closure(self.force)

    @property
    def scene_stages(self) -> tuple[str, ...]:
        """The registry's scene stages this plan runs, upstream first."""
        scored = self.predict is not None
        runs = {"extract": True, "gt_tracks": self.track_gt, "predict": scored, "merge": scored, "evaluate": scored,
                "render": scored, "gap": scored and self.city is not None}
        return tuple(name for name in names(Kind.SCENE) if runs[name])  # a new scene stage: say here when it runs

    def predict_for(self, dataset: str) -> PredictConfig | None:
        """The predict config of `dataset`'s scenes (e.g. one network checkpoint per camera rig)."""
        return dict(self.predict_by_dataset).get(dataset, self.predict)

    @property
    def gt_tracks_config(self) -> GtTracksConfig:
        return self.gt_tracks or GtTracksConfig(roi=self.extract.roi)


def run_modules(plan: RunPlan) -> tuple[str, ...]:
    """Every project module the plan's tasks may import (what a worker imports before any task):
    the stages' and what keys them (the toolchain each stage hands the store)."""
    from pipelines.registry import stage

    stages = ("index",) + plan.scene_stages + (("report",) if plan.report is not None else ())
    if plan.city is not None:
        stages += ("city",)
    modules = {"pipelines.dag"}
    for root in ("pipelines.guard", "pipelines.toolchain") + tuple(stage(s).module for s in stages):
        modules |= set(module_closure(root, reader_rule=False))
    return tuple(sorted(modules))
