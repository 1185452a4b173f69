"""The run's output folder: copies of the artifacts a user wants, plus `run.json` naming the run.

`extract`: OUT/<scene_id>/frames.parquet and gt_instances.parquet.
`build-global-maps`: every file of the report artifact (scene_report.parquet, summary.json, ...),
global_maps/<scene>.<ext> for every file of each scene's merge artifact (global_map.parquet) and
<scene>.png from its render artifact (the map with the GT beneath), city_maps/<dataset>-<location>
.parquet / .png / .gpkg / -gt.parquet (and -wgs84.parquet for AV2) from each city artifact, and run.json.

The folder is published whole: everything is written into a staging folder beside OUT, flushed to
disk, and swapped with OUT in one step (`histrackmap.fileio.atomic_folder`), so a reader sees the
previous run or this one, never a mix, and a run that fails to write leaves the previous run in
place. run.json names the run (`run_id`, the key of every artifact, the sha256 of every file
beside it) and holds the timings, which no artifact's digest covers.

The published scene_report.parquet is the report artifact's table with its `seconds_*` columns
filled from the manifests' compute times (`wall_s`): the artifact itself holds no time, so that
its digest depends on its inputs only.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_specs.city_report
import data_specs.scene_report
from data_specs.common import read_table, write_table
from histrackmap.fileio import atomic_folder, fsync_tree, sha256_file
from pipelines.cache import ArtifactRef, to_jsonable
from pipelines.dag import RunResult, SceneResult
from pipelines.outcome import run_counts
from pipelines.stages import extract, gt_tracks, merge, render, report
from pipelines.stages.city_report import CITY_REPORT_FILE

RUN_FILE = "run.json"
MAPS_FOLDER = "global_maps"
CITY_FOLDER = "city_maps"
# city artifact file -> suffix of its published name city_maps/<dataset>-<location><suffix>
CITY_FILES = {"city_map.parquet": ".parquet", "city_map.png": ".png", "city_map.gpkg": ".gpkg",
              "city_map_wgs84.parquet": "-wgs84.parquet", "city_gt.parquet": "-gt.parquet"}


class OutputError(RuntimeError):
    """The output folder cannot be written (names the folder and the cause); it keeps its old content."""


class OutputRefused(OutputError):
    """OUT is something a run must not replace (a file, a folder that is not an earlier run's output)."""


def check_out_folder(out: Path) -> Path:
    """Refuse an OUT this run must not replace, and probe that a folder can be made beside it.

    OUT may be absent, empty, or the output folder of an earlier run (it has a run.json): it is
    replaced whole. Anything else (a file, a folder of other things) is an `OutputError`.
    """
    out = Path(out).expanduser().absolute()
    if out.is_symlink():
        out = out.resolve()
    if out.exists():
        if not out.is_dir():
            raise OutputRefused(f"--out {out}: exists and is not a folder")
        try:
            entries = os.listdir(out)
        except OSError as error:
            raise OutputError(f"--out {out}: cannot read the folder ({error.strerror or error})") from error
        if entries and RUN_FILE not in entries:
            raise OutputRefused(f"--out {out}: a folder with other content and no {RUN_FILE}; each run replaces "
                              "its output folder whole, so give a new or empty folder (or an earlier run's)")
    parent = next(folder for folder in out.parents if folder.exists())  # the folders below it get made later
    try:
        os.rmdir(tempfile.mkdtemp(prefix=f".{out.name}.probe-", dir=parent))
    except OSError as error:
        raise OutputError(f"--out {out}: cannot create a folder in {parent} ({error.strerror or error}); the "
                          "output is staged beside OUT and swapped in whole") from error
    return out


def publish(out: Path, fill: Callable[[Path], None]) -> Path:
    """Write OUT whole: `fill(staging)` writes the files, then the staging folder replaces OUT."""
    out = check_out_folder(out)
    try:
        with atomic_folder(out) as staging:
            fill(staging)
            fsync_tree(staging)
    except OSError as error:
        where = f"{error.filename}: " if error.filename and Path(error.filename) != out else ""
        raise OutputError(f"{where}cannot write the output folder {out} ({error.strerror or error}); "
                          "it keeps the previous run's files") from error
    return out / RUN_FILE


def scene_names(result: RunResult) -> dict[tuple[str, str], str]:
    """Output name per (dataset, scene_id): the scene id, prefixed by the dataset if ids collide."""
    ids = [s.scene.scene_id for s in result.scenes]
    collide = len(set(ids)) != len(ids)
    return {(s.scene.dataset, s.scene.scene_id): (f"{s.scene.dataset}_{s.scene.scene_id}" if collide else s.scene.scene_id)
            for s in result.scenes}


def write_extract_outputs(result: RunResult, out: Path, *, command: str, argv: Sequence[str] = (),
                          extra: dict[str, Any] | None = None) -> Path:
    names = scene_names(result)

    def fill(staging: Path) -> None:
        for scene in result.scenes:
            if scene.failure is not None:  # a failed scene gets no folder; run.json names its error
                continue
            folder = staging / names[(scene.scene.dataset, scene.scene.scene_id)]
            _copy(scene.refs["extract"].file(extract.FRAMES_FILE), folder / extract.FRAMES_FILE)
            gt_source = (scene.refs["gt_tracks"].file(gt_tracks.GT_FILE) if "gt_tracks" in scene.refs
                         else scene.refs["extract"].file(extract.GT_FILE))
            _copy(gt_source, folder / extract.GT_FILE)
        write_run_json(result, staging, command=command, argv=argv, extra=extra)

    return publish(out, fill)


def write_build_outputs(result: RunResult, out: Path, *, command: str, argv: Sequence[str] = (),
                        extra: dict[str, Any] | None = None) -> Path:
    names = scene_names(result)

    def fill(staging: Path) -> None:
        for scene in result.scenes:
            if "merge" in scene.refs:
                name = names[(scene.scene.dataset, scene.scene.scene_id)]
                _copy(scene.refs["merge"].file(merge.GLOBAL_MAP_FILE), staging / MAPS_FOLDER / f"{name}.parquet")
                drawn = scene.refs.get("render")
                if drawn is not None and render.PNG_FILE in drawn.files:
                    _copy(drawn.file(render.PNG_FILE), staging / MAPS_FOLDER / f"{name}.png")
        for (dataset, location), ref in result.cities.items():
            for file, suffix in CITY_FILES.items():
                if file in ref.files:
                    _copy(ref.file(file), staging / CITY_FOLDER / f"{dataset}-{location}{suffix}")
        if result.report is not None:
            for file in result.report.files:  # every file the report stage made, whatever they are
                target = staging / file
                if file == report.REPORT_FILE:
                    write_table(with_seconds(read_table(result.report.file(file)), result.scenes), target)
                elif file == CITY_REPORT_FILE:
                    write_table(city_with_seconds(read_table(result.report.file(file)), result.cities), target)
                else:
                    _copy(result.report.file(file), target)
        write_run_json(result, staging, command=command, argv=argv, extra=extra)

    return publish(out, fill)


def _copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)


def stage_seconds(scene: SceneResult) -> dict[str, float]:
    """Compute time of each of the scene's artifacts (their manifests' `wall_s`)."""
    return {stage: round(ref.wall_s, 6) for stage, ref in scene.refs.items()}


def with_seconds(table: pa.Table, scenes: Sequence[SceneResult]) -> pa.Table:
    """The scene_report with `seconds_<stage>` filled from the scenes' artifacts."""
    refs = {(s.scene.dataset, s.scene.scene_id): s.refs for s in scenes}
    dataset, scene_id = table.column("dataset").to_pylist(), table.column("scene_id").to_pylist()
    from pipelines.registry import report_seconds_stages

    for stage in report_seconds_stages():  # data_specs.scene_report.SECONDS_COLUMNS (test_registry)
        column = f"seconds_{stage}"
        values = []
        for key in zip(dataset, scene_id):
            ref: ArtifactRef | None = refs.get(key, {}).get(stage)
            values.append(None if ref is None else float(ref.wall_s))
        table = table.set_column(table.schema.get_field_index(column), column, pa.array(values, pa.float64()))
    return data_specs.scene_report.validate(table, source=report.REPORT_FILE)


def city_with_seconds(table: pa.Table, cities: dict[tuple[str, str], ArtifactRef]) -> pa.Table:
    """The city_report with `seconds` filled from the city artifacts' compute time."""
    keys = zip(table.column("dataset").to_pylist(), table.column("location").to_pylist())
    values = [float(cities[k].wall_s) if k in cities else None for k in keys]
    table = table.set_column(table.schema.get_field_index("seconds"), "seconds", pa.array(values, pa.float64()))
    return data_specs.city_report.validate(table, source=CITY_REPORT_FILE)


def run_summary(result: RunResult) -> dict[str, Any]:
    scenes = []
    for scene in result.scenes:
        entry: dict[str, Any] = {"dataset": scene.scene.dataset, "scene_id": scene.scene.scene_id,
                                 "keys": {stage: ref.key for stage, ref in scene.refs.items()},
                                 "seconds": stage_seconds(scene)}
        repairs = scene.refs["extract"].meta.get("map_repairs") if "extract" in scene.refs else None
        if repairs:
            entry["map_repairs"] = repairs
        if scene.failure is not None:
            entry["error"] = scene.failure.describe()
        scenes.append(entry)
    counts = run_counts(result)
    artifacts: dict[str, Any] = {name: ref.key for name, ref in result.prior.items()}
    artifacts["index"] = {name: ref.key for name, ref in result.indexes.items()}
    artifacts["scenes"] = scenes
    if result.cities:
        artifacts["cities"] = {f"{dataset}-{location}": ref.key for (dataset, location), ref in result.cities.items()}
        artifacts["city_folds"] = {f"{dataset}-{location}": [fold.key for fold in getattr(ref, "folds", ())]
                                   for (dataset, location), ref in result.cities.items()}
    if result.report is not None:
        artifacts["report"] = result.report.key
    return {
        "run_id": result.run_id,
        "datasets": [to_jsonable(d) for d in result.plan.datasets],
        "stages": list(result.plan.scene_stages) + (["report"] if result.plan.report is not None else []),
        "n_scenes": counts["n_scenes"],
        "n_failed": counts["n_scenes_failed"],  # failed scenes (a failed city or report is not one)
        "n_cities": counts["n_cities"],
        "n_cities_failed": counts["n_cities_failed"],
        "n_failures": counts["n_failures"],
        "executed": result.executed,
        "executed_by_stage": result.executed_by_stage,
        "wall_s": round(result.wall_s, 3),
        "failures": [{"scene_id": f.scene_id, "stage": f.stage, "message": f.message} for f in result.failures],
        "artifacts": artifacts,
    }


def write_run_json(result: RunResult, folder: Path, *, command: str, argv: Sequence[str] = (),
                   extra: dict[str, Any] | None = None) -> Path:
    """`folder/run.json`, listing the sha256 of every file already in `folder` (write it last)."""
    files = {path.relative_to(folder).as_posix(): {"sha256": sha256_file(path), "size": path.stat().st_size}
             for path in sorted(folder.rglob("*")) if path.is_file()}
    document = {"command": command, "argv": list(argv), "created_unix": time.time(), **(extra or {}),
                **run_summary(result), "files": files}
    target = Path(folder) / RUN_FILE
    target.write_text(json.dumps(to_jsonable(document), indent=2, allow_nan=False) + "\n")
    return target
