"""The run's output folder: copies of the artifacts a user wants, plus `run.json` (every key used).

`extract`: OUT/<scene_id>/frames.parquet and gt_instances.parquet.
`build-global-maps`: scene_report.parquet, summary.json, report.html, global_maps/<scene>.parquet and .png.
Files are copied into place atomically (temporary file beside the target, then os.replace).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipelines.cache import to_jsonable
from histrackmap.fileio import atomic_copy, atomic_write_json
from pipelines.dag import RunResult
from pipelines.stages import extract, gt_tracks, merge, render

RUN_FILE = "run.json"


def scene_names(result: RunResult) -> dict[tuple[str, str], str]:
    """Output name per (dataset, scene_id): the scene id, prefixed by the dataset if ids collide."""
    ids = [s.scene.scene_id for s in result.scenes]
    collide = len(set(ids)) != len(ids)
    return {(s.scene.dataset, s.scene.scene_id): (f"{s.scene.dataset}_{s.scene.scene_id}" if collide else s.scene.scene_id)
            for s in result.scenes}


def write_extract_outputs(result: RunResult, out: Path, *, command: str, argv: Sequence[str] = (),
                          extra: dict[str, Any] | None = None) -> Path:
    out = Path(out)
    names = scene_names(result)
    for scene in result.scenes:
        if scene.failure is not None:  # a failed scene gets no folder; run.json names its error
            continue
        folder = out / names[(scene.scene.dataset, scene.scene.scene_id)]
        atomic_copy(scene.refs["extract"].file(extract.FRAMES_FILE), folder / extract.FRAMES_FILE)
        gt_source = (scene.refs["gt_tracks"].file(gt_tracks.GT_FILE) if "gt_tracks" in scene.refs
                     else scene.refs["extract"].file(extract.GT_FILE))
        atomic_copy(gt_source, folder / extract.GT_FILE)
    return write_run_json(result, out, command=command, argv=argv, extra=extra)


def write_build_outputs(result: RunResult, out: Path, *, command: str, argv: Sequence[str] = (),
                        extra: dict[str, Any] | None = None) -> Path:
    from pipelines.stages import report

    out = Path(out)
    names = scene_names(result)
    maps = out / "global_maps"
    written: set[str] = set()
    for scene in result.scenes:
        if "merge" not in scene.refs:
            continue
        name = names[(scene.scene.dataset, scene.scene.scene_id)]
        ref = scene.refs["merge"]
        atomic_copy(ref.file(merge.GLOBAL_MAP_FILE), maps / f"{name}.parquet")
        written.add(f"{name}.parquet")
        drawn = scene.refs.get("render")
        if drawn is not None and render.PNG_FILE in drawn.files:
            atomic_copy(drawn.file(render.PNG_FILE), maps / f"{name}.png")
            written.add(f"{name}.png")
    if maps.is_dir():  # maps of an earlier run's scenes would read as this run's
        for stale in maps.iterdir():
            if stale.suffix in (".parquet", ".png") and stale.name not in written:
                stale.unlink()
    if result.report is not None:
        atomic_copy(result.report.file(report.REPORT_FILE), out / report.REPORT_FILE)
        atomic_copy(result.report.file(report.SUMMARY_FILE), out / report.SUMMARY_FILE)
        atomic_copy(result.report.file(report.HTML_FILE), out / report.HTML_FILE)
    return write_run_json(result, out, command=command, argv=argv, extra=extra)


def run_summary(result: RunResult) -> dict[str, Any]:
    scenes = []
    for scene in result.scenes:
        entry: dict[str, Any] = {"dataset": scene.scene.dataset, "scene_id": scene.scene.scene_id,
                                 "keys": {stage: ref.key for stage, ref in scene.refs.items()}}
        if scene.failure is not None:
            entry["error"] = scene.failure.describe()
        scenes.append(entry)
    artifacts: dict[str, Any] = {name: ref.key for name, ref in result.prior.items()}
    artifacts["index"] = {name: ref.key for name, ref in result.indexes.items()}
    artifacts["scenes"] = scenes
    if result.report is not None:
        artifacts["report"] = result.report.key
    return {
        "datasets": [to_jsonable(d) for d in result.plan.datasets],
        "stages": list(result.plan.scene_stages) + (["report"] if result.plan.report is not None else []),
        "n_scenes": len(result.scenes),
        "n_failed": len({(f.scene_id, f.stage) for f in result.failures}),
        "executed": result.executed,
        "executed_by_stage": result.executed_by_stage,
        "wall_s": round(result.wall_s, 3),
        "failures": [{"scene_id": f.scene_id, "stage": f.stage, "message": f.message} for f in result.failures],
        "artifacts": artifacts,
    }


def write_run_json(result: RunResult, out: Path, *, command: str, argv: Sequence[str] = (),
                   extra: dict[str, Any] | None = None) -> Path:
    document = {"command": command, "argv": list(argv), "created_unix": time.time(), **(extra or {}),
                **run_summary(result)}
    target = Path(out) / RUN_FILE
    atomic_write_json(target, to_jsonable(document), indent=2, trailing_newline=True)
    return target
