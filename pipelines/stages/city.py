"""City stages: each location's scenes fused into one city map (histrackmap.city), then scored.

One Dask task per location (`CityTask`), after every scene's `merge` and `gap`. Inside it:
- `city_fold`, one artifact per scene, in scene time order (first keyframe's timestamp, then
  scene id): inputs the previous fold step's artifact, the scene's extract, gap (its vector GT,
  computed per scene in parallel: pipelines.stages.gap) and merge;
  out the city map, city GT and folded scenes after that scene. Why a fold per scene, not tiles:
  GlobalMapNet's builder, and our evidence counters, are sequential (a scene updates what the
  earlier ones built), so the natural incremental unit is one step per scene. A scene added
  after the last one costs one step (and the score); a warm rerun only verifies; a scene that
  falls earlier in time recomputes the steps from its place on. Tiles would make far-apart
  scenes independent, but elements cross tile borders and the order would still chain each tile.
- `city`: the last fold step scored (city G-mAP, GAP, by drive count) and published
  (histrackmap.city.publish: GeoParquet, GeoPackage, WGS84 for AV2, PNG, metrics, view). The
  score keeps its per-element inputs (histrackmap.city.score_table: masks, FPS points, drive
  counts, GAP's cut GT) in its artifact; the next run's score of the same chain (a scene added)
  starts from those of the latest earlier step that was scored, so it recomputes only the elements
  the new steps touched. The result is the same from nothing (no input of the key).
A scene whose own stages failed is left out of its city (named in the city's meta); a fold that
refuses a scene (another city's frame, an empty map, poses off the map) fails the location with
that scene named, and publishes nothing for it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from histrackmap.city.config import CityConfig
from histrackmap.city.fold import fold_scene
from histrackmap.city.gt import CityGT, fold_gt_tracks
from histrackmap.city.metrics import city_metrics
from histrackmap.city.score_inputs import ScoreInputs
from histrackmap.city.score_table import INPUT_FILES, read_score_inputs, write_score_inputs
from histrackmap.city.scene_gt import city_gmn_map, fold_gmn, read_city_gmn, write_city_gmn
from histrackmap.city.publish import METRICS_FILE, VIEW_FILE, write_city_outputs
from histrackmap.viz.city_png import render_city
from histrackmap.city.table import GT_FILE, city_paths, empty_city, read_city, read_gt, write_city, write_gt
from histrackmap.merge.geoparquet import frame_name_of
from histrackmap.metrics.config import MetricsConfig
from histrackmap.types import Roi
from pipelines.cache import ArtifactRef, ArtifactStore, action_key
from pipelines.codedigest import stage_code_digest
from pipelines.stages import extract, merge
from pipelines.stages.gap import read_gmn, read_scene_gt
from pipelines.stages.common import StageFailure
from pipelines.toolchain import stage_toolchain

log = logging.getLogger(__name__)
FOLD = "city_fold"
FOLD_VERSION = 1
NAME = "city"
VERSION = 1


@dataclass(frozen=True)
class CityStageConfig:
    city: CityConfig = field(default_factory=CityConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    png: bool = True


def city_stage_config(roi: Roi) -> CityStageConfig:
    """The build's city config for an ROI (the fold's driven areas and the metrics' thresholds)."""
    return CityStageConfig(city=CityConfig(roi=roi), metrics=MetricsConfig(roi=roi))


def run_city_fold(store: ArtifactStore, previous: ArtifactRef | None, extracted: ArtifactRef, scene_gt: ArtifactRef,
                  merged: ArtifactRef, config: CityStageConfig, *, dataset: str, location: str,
                  force: bool = False) -> ArtifactRef:
    """One fold step: the scene of `extracted` folded into the city of `previous` (None: the first)."""
    def compute(folder: Path) -> dict:
        scene_map = merge.read_global_map(merged)
        scene_id = extracted.meta.get("scene_id", "")
        if previous is None:
            city, city_gt = empty_city(dataset, location, frame_name_of(scene_map)), CityGT(dataset, location)
        else:
            city, city_gt = read_city(*city_paths(previous.path)), read_gt(Path(previous.path) / GT_FILE)
        frames = extract.read_frames(extracted)
        city, stats = fold_scene(city, scene_id, scene_map, frames, config.city)
        city_gt = fold_gt_tracks(city_gt, scene_id, read_scene_gt(scene_gt), frames.num_rows)
        write_city(city, *city_paths(folder))
        write_gt(city_gt, city.frame, folder / GT_FILE)
        write_city_gmn(fold_gmn(None if previous is None else read_city_gmn(previous.path), read_gmn(scene_gt)), folder)
        return {"dataset": dataset, "location": location, "scene_id": scene_id, "fold_index": len(city.scenes) - 1,
                "n_elements": len(city.elements), "n_gt": len(city_gt.elements),
                "stats": {"matched": stats.n_matched, "new": stats.n_new, "unseen": stats.n_unseen,
                          "dropped": stats.n_dropped, "deduped": stats.n_deduped}}

    inputs: dict[str, ArtifactRef] = {"extract": extracted, "gap": scene_gt, "merge": merged}
    if previous is not None:
        inputs["previous"] = previous
    return store.run(FOLD, FOLD_VERSION, config={"city": config.city, "dataset": dataset, "location": location},
                     inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute, force=force)


def _score_key(config: CityStageConfig, skipped: tuple[str, ...]) -> dict:
    return {"config": config, "skipped": list(skipped)}


def kept_score_inputs(store: ArtifactStore, earlier: tuple[ArtifactRef, ...], config: CityStageConfig,
                      skipped: tuple[str, ...]) -> ScoreInputs | None:
    """The per-element score inputs of the latest earlier fold step of this chain that was scored with
    this config (a run before this one), or None. They only save work: the score is the same from
    them as from nothing (`histrackmap.city.score_inputs`), so they are no input of the score's key."""
    code = stage_code_digest(__name__)
    for step in reversed(earlier):
        ref = store.lookup(NAME, action_key(NAME, VERSION, _score_key(config, skipped), {"city_fold": step}, code=code,
                                                toolchain=stage_toolchain(__name__)))
        if ref is not None and all(name in ref.files for name in INPUT_FILES):
            try:
                return read_score_inputs(ref.path, config.metrics)
            except (OSError, ValueError, pa.ArrowException) as error:  # a damaged copy: score from nothing
                log.warning("city %s: the kept score inputs of %s are unreadable (%s); scoring from scratch",
                            step.meta.get("location", ""), ref.key[:12], error)
    return None


def run_city_score(store: ArtifactStore, folded: ArtifactRef, config: CityStageConfig, *, skipped: tuple[str, ...] = (),
                   force: bool = False, earlier: tuple[ArtifactRef, ...] = ()) -> ArtifactRef:
    """The last fold step scored and published; `skipped`: the location's scenes left out (failed);
    `earlier`: the chain's fold steps before `folded` (the score starts from the inputs kept by the
    latest of them that was scored, `kept_score_inputs`)."""
    def compute(folder: Path) -> dict:
        city, city_gt = read_city(*city_paths(folded.path)), read_gt(Path(folded.path) / GT_FILE)
        inputs = kept_score_inputs(store, earlier, config, skipped) or ScoreInputs(config.metrics)
        gmn = read_city_gmn(folded.path)
        write_city_gmn(gmn, folder)  # what GMN_* was scored on, beside the city GT
        metrics = city_metrics(city, city_gt, config.metrics, city_gmn_map(*gmn), inputs=inputs)
        log.info("city %s/%s score: %d of %d GT and %d of %d fused elements made afresh, %d GT cut again%s",
                 city.dataset, city.location, inputs.last["gt_new"], len(city_gt.elements), inputs.last["pred_new"],
                 len(city.elements), inputs.last["gt_cut"], " (drive counts recounted)" if inputs.last["recounted"] else "")
        write_score_inputs(inputs, folder)
        area = shapely.union_all([s.area for s in city.scenes]).area if city.scenes else 0.0
        summary = {
            "dataset": city.dataset, "location": city.location, "frame": city.frame,
            "scenes": list(city.scene_ids()), "scenes_skipped": list(skipped),
            "n_elements": len(city.elements), "n_gt": len(city_gt.elements), "n_dropped": city.n_dropped,
            "area_driven_km2": area / 1e6, "metrics": metrics,
        }
        write_city_outputs(city, city_gt, summary, folder, render=render_city if config.png else None)
        return {"dataset": city.dataset, "location": city.location, "n_scenes": len(city.scenes),
                "GmAP": metrics["all"]["GmAP"], "GMN_mGAP": metrics["all"]["GMN_mGAP"]}

    return store.run(NAME, VERSION, config=_score_key(config, skipped), inputs={"city_fold": folded},
                     code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute, force=force)


def scene_start_ns(extracted: ArtifactRef) -> int:
    """The scene's first keyframe time (what orders the fold)."""
    column = pq.read_table(extracted.file(extract.FRAMES_FILE), columns=["timestamp_ns"]).column("timestamp_ns")
    return int(column.to_numpy().min()) if len(column) else 0


@dataclass(frozen=True)
class CityRef(ArtifactRef):
    """The city task's value: its score artifact, with the fold steps that made its city (fold order),
    so that the run's log, counts and run.json name them."""

    folds: tuple[ArtifactRef, ...] = field(default=(), compare=False)

    @classmethod
    def of(cls, ref: ArtifactRef, folds: tuple[ArtifactRef, ...]) -> "CityRef":
        return cls(**{f.name: getattr(ref, f.name) for f in dataclasses.fields(ArtifactRef)}, folds=folds)

    def fold_counts(self) -> dict[str, int]:
        """{"computed": fold steps this call ran, "cached": steps served from the store}."""
        computed = sum(1 for f in self.folds if f.executed)
        return {"computed": computed, "cached": len(self.folds) - computed}


@dataclass(frozen=True)
class CityTask:
    """The graph task of one location: gets, per scene of the location, its (extract, gap, merge)
    values flattened; folds the good scenes in time order, then scores."""

    store: ArtifactStore
    dataset: str
    location: str
    scene_ids: tuple[str, ...]
    config: CityStageConfig
    force_fold: bool = False
    force_score: bool = False
    stage: str = NAME

    @property
    def scene_id(self) -> str:
        return f"{self.dataset}-{self.location}"

    def run(self, *values: ArtifactRef | StageFailure) -> CityRef:
        """Fold and score the location from its scenes' (extract, gap, merge) values, flattened; a
        scene with a failed stage is left out (named in the city's meta). Runs as a
        `pipelines.guard.GuardedTask`, which turns what it raises into the location's failure."""
        triples, skipped = [], []
        for k, scene_id in enumerate(self.scene_ids):
            triple = values[3 * k:3 * k + 3]
            if any(isinstance(v, StageFailure) for v in triple):
                skipped.append(scene_id)
            else:
                triples.append(tuple(triple))
        return self._fold_and_score(triples, tuple(skipped))

    def _fold_and_score(self, triples: list[tuple[ArtifactRef, ...]], skipped: tuple[str, ...]) -> CityRef:
        if not triples:
            raise ValueError(f"city {self.dataset}/{self.location}: no scene to fold (all failed: {', '.join(skipped)})")
        ordered = sorted(triples, key=lambda t: (scene_start_ns(t[0]), t[0].meta.get("scene_id", "")))
        previous: ArtifactRef | None = None
        folds = []
        for extracted, gt, merged in ordered:  # a refused scene raises, naming the scene
            previous = run_city_fold(self.store, previous, extracted, gt, merged, self.config, dataset=self.dataset,
                                     location=self.location, force=self.force_fold)
            folds.append(previous)
        score = run_city_score(self.store, previous, self.config, skipped=skipped, force=self.force_score,
                               earlier=tuple(folds[:-1]))
        return CityRef.of(score, tuple(folds))


def read_city_metrics(ref: ArtifactRef) -> dict:
    return json.loads(ref.file(METRICS_FILE).read_text())


def read_city_view_text(ref: ArtifactRef) -> str:
    return ref.file(VIEW_FILE).read_text()
