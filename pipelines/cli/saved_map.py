"""`build-global-maps --predictions MAP.json` where MAP.json is GlobalMapNet's saved global map
(`MapBuilder.save_map`: meta_info, poses, map_elements; histrackmap.city.replay): its map scored as a
city map, with no predict, merge or fold of ours (the file already is the fused map).

The run: the DAG up to `gt_tracks` over the dataroot's scenes (`--scenes`, or every scene of the
split); the scenes the saved map drove (its location, and at least half of their keyframes within
`SAME_POSE_M` of one of the file's poses) give the city GT (their GT tracks joined as the city stage
joins them, in time order); the saved map is scored against it with the city metrics (G-mAP, and
GlobalMapNet's GAP on the file's own driven area), all and by drive count. OUT holds
city_maps/<dataset>-<location>/ (city_metrics.json, city_map.png, the GeoParquet / GeoPackage files)
and run.json (the scenes' artifact keys, which scenes made the GT, the metrics). A saved map that no
scene of the dataroot drove is refused, naming the file.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipelines.cli.common import UsageError, check_dataroot, check_out, executor_of, extract_config, finish, \
    open_store, refused_before_run

log = logging.getLogger("pipelines")
SAME_POSE_M = 0.5  # a scene's keyframe is one the saved map drove when one of its poses is this close


def is_globalmapnet_map(path: Path) -> bool:
    """True for a JSON file holding a GlobalMapNet saved map (an object with map_elements and meta_info)."""
    if path.suffix.lower() != ".json" or not path.is_file():
        return False
    try:
        with open(path, "rb") as stream:
            head = stream.read(1 << 16)
    except OSError:
        return False
    return head.lstrip()[:1] == b"{" and (b'"map_elements"' in head or b'"meta_info"' in head)


def scenes_driven(saved_xy: np.ndarray, scenes: list[tuple[str, np.ndarray]]) -> list[str]:
    """The scene ids (in the given order) with at least half of their keyframes' ego positions within
    `SAME_POSE_M` of one of the saved map's poses."""
    from scipy.spatial import cKDTree

    if not len(saved_xy):
        return []
    tree = cKDTree(saved_xy[:, :2])
    out = []
    for scene_id, ego_xy in scenes:
        distance, _ = tree.query(ego_xy[:, :2])
        if len(ego_xy) and np.count_nonzero(distance <= SAME_POSE_M) * 2 >= len(ego_xy):
            out.append(scene_id)
    return out


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from data_specs.common import poses_to_numpy
    from histrackmap.city.gt import CityGT, fold_gt_tracks, scene_gt_tracks
    from histrackmap.city.metrics import city_metrics
    from histrackmap.city.publish import write_city_outputs
    from histrackmap.city.replay import globalmapnet_city, read_globalmapnet_map
    from histrackmap.city.state import CityError
    from histrackmap.metrics.config import MetricsConfig
    from pipelines.dag import RunPlan, run_plan
    from pipelines.outputs import publish, write_run_json
    from pipelines.stages import extract, gt_tracks
    from pipelines.stages.common import DatasetRef

    with refused_before_run():
        if args.dataset == "demo":
            raise UsageError("--predictions of a GlobalMapNet saved map needs --dataset nuscenes or av2 and its "
                             "--dataroot (the GT comes from the scenes the map drove)")
        dataroot = check_dataroot(args.dataset, args.dataroot, args.split)
        check_out(args.out)
        try:
            saved = read_globalmapnet_map(args.predictions, args.dataset)
        except CityError as error:
            raise UsageError(str(error)) from None
        plan = RunPlan(datasets=(DatasetRef(args.dataset, str(dataroot), args.split),),
                       extract=extract_config(args.roi, args.split), scenes=tuple(args.scenes),
                       force=frozenset(args.force))
    store = open_store(args.cache)
    with executor_of(args) as executor:
        log.info("GlobalMapNet saved map %s (%s, %d elements): GT from %s/%s on %s, cache %s", args.predictions,
                 saved.location, saved.table.num_rows, args.dataset, args.split, executor.description, store.root)
        result = run_plan(plan, store, executor, progress=not args.no_progress)
    candidates = []
    for scene in result.scenes:
        if scene.failure is None and scene.scene.location == saved.location:
            frames = extract.read_frames(scene.refs["extract"])
            start = int(frames.column("timestamp_ns").to_numpy().min())
            candidates.append((start, scene, frames))
    candidates.sort(key=lambda c: (c[0], c[1].scene.scene_id))
    driven = set(scenes_driven(saved.global_SE3_ego[:, :2, 3],
                               [(s.scene.scene_id, poses_to_numpy(f.column("ego2global"))[:, :2, 3])
                                for _, s, f in candidates]))
    if not driven:  # bad input found by the run: exit 2, naming the file
        raise UsageError(f"{args.predictions}: no scene of {args.dataset}/{args.split} in {saved.location} drove "
                             f"its poses (none has half of its keyframes within {SAME_POSE_M:g} m of them): "
                         "a map of another dataroot or split?")
    gt = CityGT(args.dataset, saved.location)
    for _, scene, frames in candidates:
        if scene.scene.scene_id in driven:
            tracks = scene_gt_tracks(frames, gt_tracks.read_gt(scene.refs["gt_tracks"]))
            gt = fold_gt_tracks(gt, scene.scene.scene_id, tracks, frames.num_rows)
    city = globalmapnet_city(saved, args.dataset, args.roi)
    metrics = city_metrics(city, gt, MetricsConfig(roi=args.roi))
    name = f"{args.dataset}-{saved.location}"
    summary = {"dataset": args.dataset, "location": saved.location, "frame": city.frame,
               "saved_map": str(args.predictions), "scenes": sorted(driven), "n_elements": len(city.elements),
               "n_gt": len(gt.elements), "metrics": metrics}
    log.info("GlobalMapNet saved map %s: G-mAP %s, GAP %s over the GT of %d scene(s)", name,
             _pct(metrics["all"]["GmAP"]), _pct(metrics["all"]["GMN_mGAP"]), len(driven))

    def fill(staging: Path) -> None:
        write_city_outputs(city, gt, summary, staging / "city_maps" / name)
        write_run_json(result, staging, command="build-global-maps", argv=argv,
                       extra={"cache": str(store.root), "scheduler": executor.description, "predictor": "globalmapnet",
                              "saved_map": {"path": str(args.predictions), "location": saved.location,
                                            "gt_scenes": sorted(driven), "GmAP": metrics["all"]["GmAP"],
                                            "GMN_mGAP": metrics["all"]["GMN_mGAP"]}})

    return finish(result, publish(args.out, fill))


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


__all__ = ["is_globalmapnet_map", "run", "scenes_driven"]
