"""The stages of a build, each declared once: `STAGES`, in dependency order.

A `Stage` says what the rest of the runner needs to know of a stage: its name and version (its
module's `NAME` / `VERSION`), whether it runs once per scene, per location or per run, the stages
whose artifacts are its inputs (the graph's edges), the stages it depends on outside the graph
(`after`: the demo data an index lists, the scene list an extract reads, the network a predict
runs), its config type, the files it writes and the functions that read them. From it come the
graph's wiring (`pipelines.graph`, `pipelines.city_graph`), what `--force` recomputes
(`forced_closure`), the `--force` choices, the scene report's key and seconds columns, the
README's stage table (`stage_table`; tests/pipelines/test_registry.py holds the README to it) and
each stage's toolchain (`pipelines.toolchain`: the library versions its action key covers).

This module imports every stage module (about 1 s); the command line reads only the names, and
those through `pipelines.cli.common.StageNames` when it needs them.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from histrackmap.city import publish as city_publish
from histrackmap.city import score_table as city_score_table
from histrackmap.city import table as city_table
from histrackmap.city.scene_gt import CITY_GMN_FILES
from histrackmap.metrics import scene as scene_metrics
from pipelines.cache import ArtifactRef
from pipelines.stages import (city, city_report, demo_data, evaluate, extract, gap, gt_tracks, index, merge, predict,
                              render, report, train)


class Kind(enum.Enum):
    """How often a stage runs in a build."""

    SCENE = "scene"  # one Dask task per (scene, stage)
    LOCATION = "location"  # inside the one task of each (dataset, location)
    RUN = "run"  # once per run (index: once per dataset; train: its own command, once per dataset)


@dataclass(frozen=True)
class Stage:
    """One stage, as the runner sees it. `inputs`: stages whose artifacts enter its action key (the
    graph's edges, in the order its run function takes them); `after`: stages whose output it uses
    outside the graph; `what`: one line for the README's table."""

    name: str
    version: int
    kind: Kind
    module: str
    config: type | None
    inputs: tuple[str, ...]
    files: tuple[str, ...]
    readers: tuple[Callable[[ArtifactRef], Any], ...]
    what: str
    after: tuple[str, ...] = ()
    report_key: bool = False  # scene_report has a `key_<name>` column
    report_seconds: bool = False  # scene_report has a `seconds_<name>` column

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"stage name {self.name!r} is not an identifier")
        if self.version < 1:
            raise ValueError(f"stage {self.name}: version {self.version} < 1")
        if self.name in self.inputs + self.after:
            raise ValueError(f"stage {self.name} depends on itself")
        if (self.report_key or self.report_seconds) and self.kind is not Kind.SCENE:
            raise ValueError(f"stage {self.name}: only scene stages have scene_report columns")


STAGES: tuple[Stage, ...] = (
    Stage(demo_data.NAME, demo_data.VERSION, Kind.RUN, demo_data.__name__, demo_data.DemoKey, inputs=(),
          files=(f"{demo_data.DATA_FOLDER}/",), readers=(), what="the synthetic nuScenes and AV2 datasets (generator version + seed)"),
    Stage(index.NAME, index.VERSION, Kind.RUN, index.__name__, index.IndexConfig, inputs=(),
          files=(index.SCENES_FILE,), readers=(index.read_scenes,), after=("demo_data",),
          what="a dataset split's scene list"),
    Stage(extract.NAME, extract.VERSION, Kind.SCENE, extract.__name__, extract.ExtractKey, inputs=(),
          files=(extract.FRAMES_FILE, extract.GT_FILE), readers=(extract.read_frames, extract.read_gt),
          after=("index",), report_key=True, report_seconds=True, what="one scene of the dataset: frames, GT"),
    Stage(gt_tracks.NAME, gt_tracks.VERSION, Kind.SCENE, gt_tracks.__name__, gt_tracks.GtTracksConfig,
          inputs=("extract",), files=(gt_tracks.GT_FILE,), readers=(gt_tracks.read_gt,), report_key=True,
          what="the GT with `gt_track_id` filled"),
    Stage(train.NAME, train.VERSION, Kind.RUN, train.__name__, train.TrainStageConfig, inputs=("extract", "gt_tracks"),
          files=(train.WEIGHTS_FILE, train.LEARNING_FILE), readers=(),
          what="a network trained on a split's scenes (`python -m pipelines train`)"),
    Stage(predict.NAME, predict.VERSION, Kind.SCENE, predict.__name__, predict.PredictConfig,
          inputs=("extract", "gt_tracks"), files=(predict.PREDICTIONS_FILE,), readers=(predict.read_predictions,),
          after=("train",), report_key=True, report_seconds=True,
          what="predictions with track ids and scores (gt_tracks: the simulator only)"),
    Stage(merge.NAME, merge.VERSION, Kind.SCENE, merge.__name__, merge.MergeStageConfig, inputs=("extract", "predict"),
          files=(merge.GLOBAL_MAP_FILE,), readers=(merge.read_global_map,), report_key=True, report_seconds=True,
          what="the scene's global vector map (GeoParquet)"),
    Stage(evaluate.NAME, evaluate.VERSION, Kind.SCENE, evaluate.__name__, evaluate.EvaluateConfig,
          inputs=("extract", "gt_tracks", "predict", "merge"),
          files=(scene_metrics.SUMMARY_FILE, scene_metrics.RECORDS_FILE, evaluate.GLOBAL_GT_FILE, evaluate.MATCHES_FILE),
          readers=(evaluate.read_metrics, evaluate.read_match_tables), report_key=True, report_seconds=True,
          what="mAP, C-mAP, G-mAP of the scene and their match records"),
    Stage(render.NAME, render.VERSION, Kind.SCENE, render.__name__, render.RenderConfig,
          inputs=("extract", "merge", "evaluate"), files=(render.PNG_FILE, render.VIEW_FILE),
          readers=(render.read_view_text,), what="the global map over its GT (PNG) and the page's scene view"),
    Stage(gap.NAME, gap.VERSION, Kind.SCENE, gap.__name__, gap.GapConfig, inputs=("extract", "gt_tracks", "merge"),
          files=(gap.SCENE_GT_FILE, gap.GMN_GT_FILE, gap.SOURCES_FILE, gap.RECORDS_FILE),
          readers=(gap.read_scene_gt, gap.read_gmn, gap.read_gap_records),
          what="the scene's GT, both protocols (its GT tracks; GlobalMapNet's GT map near it) and GlobalMapNet's "
               "GAP records of its map (with city maps)"),
    Stage(city.FOLD, city.FOLD_VERSION, Kind.LOCATION, city.__name__, city.CityStageConfig,
          inputs=("extract", "gap", "merge"),
          files=(city_table.MAP_FILE, city_table.SCENES_FILE, city_table.GT_FILE, *CITY_GMN_FILES),
          readers=(),
          what="one scene folded into its location's city map, in time order (the previous step in)"),
    Stage(city.NAME, city.VERSION, Kind.LOCATION, city.__name__, city.CityStageConfig, inputs=("city_fold",),
          files=(city_table.MAP_FILE, city_table.SCENES_FILE, city_table.GT_FILE, *CITY_GMN_FILES, city_publish.GPKG_FILE,
                 city_publish.WGS84_FILE, city_publish.PNG_FILE, city_publish.METRICS_FILE, city_publish.VIEW_FILE,
                 *city_score_table.INPUT_FILES),
          readers=(city.read_city_metrics, city.read_city_view_text),
          what="the last fold step scored (city G-mAP, GAP) and published, with its per-element score inputs "
               "(the next run's score of the chain starts from them)"),
    Stage(report.NAME, report.VERSION, Kind.RUN, report.__name__, report.ReportConfig,
          inputs=("extract", "gt_tracks", "predict", "merge", "evaluate", "render", "gap", "city"),
          files=(report.REPORT_FILE, report.SUMMARY_FILE, report.HTML_FILE, city_report.CITY_REPORT_FILE),
          readers=(), what="scene_report.parquet, summary.json, report.html (and city_report.parquet)"),
)
"""Upstream first: each stage depends only on stages before it (checked below)."""

BY_NAME: dict[str, Stage] = {stage.name: stage for stage in STAGES}


def _check(stages: tuple[Stage, ...]) -> None:
    seen: set[str] = set()
    for stage in stages:
        if stage.name in seen:
            raise ValueError(f"stage {stage.name} declared twice")
        late = [name for name in stage.inputs + stage.after if name not in seen]
        if late:
            raise ValueError(f"stage {stage.name} depends on {', '.join(late)}, declared after it (or never)")
        seen.add(stage.name)


_check(STAGES)


def stage(name: str) -> Stage:
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown stage {name!r} (known: {', '.join(BY_NAME)})") from None


def names(kind: Kind | None = None) -> tuple[str, ...]:
    """Stage names, upstream first (of one kind)."""
    return tuple(s.name for s in STAGES if kind is None or s.kind is kind)


@lru_cache(maxsize=None)
def downstream(name: str) -> frozenset[str]:
    """Every stage that reads `name`'s output, directly or through others (not `name` itself)."""
    stage(name)
    found: set[str] = set()
    for other in STAGES:  # upstream first: a stage's readers come after it
        if name in other.inputs + other.after or found & set(other.inputs + other.after):
            found.add(other.name)
    return frozenset(found)


def forced_closure(stages: frozenset[str] | set[str] | tuple[str, ...]) -> frozenset[str]:
    """The stages `--force` recomputes: the named ones and everything downstream of them."""
    unknown = set(stages) - set(BY_NAME)
    if unknown:
        raise ValueError(f"unknown stage(s) {', '.join(sorted(unknown))} (known: {', '.join(BY_NAME)})")
    closure = set(stages)
    for name in stages:
        closure |= downstream(name)
    return frozenset(closure)


def report_key_stages() -> tuple[str, ...]:
    """Stages with a `key_<stage>` column in scene_report (data_specs.scene_report.KEY_COLUMNS)."""
    return tuple(s.name for s in STAGES if s.report_key)


def report_seconds_stages() -> tuple[str, ...]:
    """Stages with a `seconds_<stage>` column in scene_report (data_specs.scene_report.SECONDS_COLUMNS)."""
    return tuple(s.name for s in STAGES if s.report_seconds)


def stage_table() -> str:
    """The README's stage table (Markdown), made from `STAGES`: inputs in brackets are used
    outside the graph (`after`); the last column is what `--force STAGE` recomputes beside it."""
    lines = ["| stage | once per | inputs | writes (may write) | what | `--force` it also recomputes |",
             "|---|---|---|---|---|---|"]
    for s in STAGES:
        inputs = ", ".join(s.inputs + tuple(f"({name})" for name in s.after)) or "-"
        files = ", ".join(f"`{f}`" for f in s.files)
        also = ", ".join(name for name in names() if name in downstream(s.name)) or "nothing else"
        lines.append(f"| `{s.name}` | {s.kind.value} | {inputs} | {files} | {s.what} | {also} |")
    return "\n".join(lines)
