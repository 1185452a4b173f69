"""`gap` stage: a scene's GT for the city stages, both protocols (histrackmap.city.scene_gt), and
GlobalMapNet's GAP of its global map (histrackmap.metrics.gap).

Inputs extract (poses), gt_tracks (GT with track ids), merge (the scene's global map) and the
scene's vector map file (fingerprinted); out:
- `scene_gt.parquet` (paper protocol): one row per GT track, the union of its observations in the
  scene's global frame (histrackmap.city.gt.scene_gt_tracks), GeoParquet; what the city stage
  joins into the city GT (G-mAP);
- `gmn_gt.parquet` (GlobalMapNet's protocol): the elements of the location's GT map as
  GlobalMapNet builds it that meet the scene's driven area (ego poses), uncut, with their index;
  AV2 also `gmn_sources.parquet`, the log map's records (a city's GMN GT is built from its logs');
- `gap_records.parquet`: per class and threshold, each global-map element's TP / FP against
  the GMN GT cut to the scene's driven area, and the GT count: the records pool over scenes (report).
A per-scene stage (parallel over scenes, cached), run when the plan builds city maps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely

from data_specs.common import poses_to_numpy, read_table, write_table
from data_specs.global_map import geo_metadata
from histrackmap.city.gmn_gt import GmnMap
from histrackmap.city.gt import scene_gt_tracks
from histrackmap.city.region import driven_area
from histrackmap.city.scene_gt import (SOURCES_SCHEMA, gmn_from_table, gmn_table, load_gmn_map, map_file,
                                       sources_table)
from histrackmap.merge.geoparquet import to_shapely
from histrackmap.metrics.gap import GapRecords, clip_gt, gap_records, gap_thresholds
from histrackmap.types import ROI_60X30, MapClass, Roi
from pipelines.cache import ArtifactRef, ArtifactStore, fingerprint_files
from pipelines.codedigest import stage_code_digest
from pipelines.stages import extract, gt_tracks, merge
from pipelines.stages.common import DatasetRef, SceneRecord
from pipelines.toolchain import stage_toolchain

NAME = "gap"
VERSION = 2
SCENE_GT_FILE = "scene_gt.parquet"
GMN_GT_FILE = "gmn_gt.parquet"
SOURCES_FILE = "gmn_sources.parquet"
RECORDS_FILE = "gap_records.parquet"

SCENE_GT_SCHEMA = pa.schema([("class_id", pa.int8()), ("gt_track_id", pa.int64()), ("geometry", pa.binary())])
RECORDS_SCHEMA = pa.schema([("class_id", pa.int8()), ("instance_id", pa.int64()), ("score", pa.float64()),
                            ("tp", pa.list_(pa.float64())), ("fp", pa.list_(pa.float64()))])


@dataclass(frozen=True)
class GapConfig:
    roi: Roi = ROI_60X30


def scene_gap(frames: pa.Table, gmn_gt: GmnMap, global_map: pa.Table, roi: Roi) -> list[GapRecords]:
    """GAP records of one scene, per class (ped, divider, boundary): its global map against the
    GMN GT cut to its driven area (ego poses), as GlobalMapNet's `SceneEvaluate.evaluate`."""
    area = driven_area(poses_to_numpy(frames.column("ego2global")), roi)
    geoms = to_shapely(global_map)
    classes = global_map.column("class_id").to_numpy().astype(np.int64)
    scores = global_map.column("score").to_numpy().astype(np.float64)
    out = []
    for c in MapClass:
        rows = np.flatnonzero(classes == int(c))
        preds = [shapely.get_coordinates(geoms[r].exterior if c == MapClass.PED_CROSSING else geoms[r]) for r in rows]
        out.append(gap_records(preds, scores[rows], clip_gt(gmn_gt.of_class(int(c)), area), gap_thresholds(roi)))
    return out


def run_gap(store: ArtifactStore, extracted: ArtifactRef, gt: ArtifactRef, merged: ArtifactRef, config: GapConfig, *,
            dataset: DatasetRef, scene: SceneRecord, force: bool = False) -> ArtifactRef:
    relative = map_file(dataset.dataset, scene.location, scene.files)

    def compute(folder: Path) -> dict:
        frames = extract.read_frames(extracted)
        tracks = scene_gt_tracks(frames, gt_tracks.read_gt(gt))
        table = pa.table({"class_id": pa.array([t[0] for t in tracks], pa.int8()),
                          "gt_track_id": pa.array([t[1] for t in tracks], pa.int64()),
                          "geometry": pa.array([shapely.to_wkb(t[2]) for t in tracks], pa.binary())},
                         schema=SCENE_GT_SCHEMA)
        types = sorted({t[2].geom_type for t in tracks})
        table = table.replace_schema_metadata(geo_metadata(merged.meta.get("frame", ""), types, None))
        write_table(table, folder / SCENE_GT_FILE)
        location_map, sources = load_gmn_map(dataset.dataset, dataset.root_path, relative, scene.location)
        area = driven_area(poses_to_numpy(frames.column("ego2global")), config.roi)
        near = gmn_table(location_map, location_map.meeting(area))
        write_table(near, folder / GMN_GT_FILE)
        write_table(sources_table(sources) if sources is not None else SOURCES_SCHEMA.empty_table(),
                    folder / SOURCES_FILE)
        global_map = merge.read_global_map(merged)
        ids = global_map.column("instance_id").to_numpy()
        classes = global_map.column("class_id").to_numpy()
        parts = scene_gap(frames, gmn_from_table(near)[1], global_map, config.roi)
        rows = []
        for c, part in zip(MapClass, parts):
            for k, instance in enumerate(ids[classes == int(c)]):
                rows.append({"class_id": int(c), "instance_id": int(instance), "score": float(part.score[k]),
                             "tp": part.tp[k].tolist(), "fp": part.fp[k].tolist()})
        write_table(pa.Table.from_pylist(rows, schema=RECORDS_SCHEMA), folder / RECORDS_FILE)
        return {"scene_id": extracted.meta.get("scene_id"), "n_gt": [p.n_gt for p in parts],
                "n_gmn_elements": near.num_rows, "thresholds": list(gap_thresholds(config.roi))}

    return store.run(NAME, VERSION, config={"gap": config, "map_file": relative},
                     inputs={"extract": extracted, "gt_tracks": gt, "merge": merged},
                     fingerprint=fingerprint_files(dataset.root_path, (relative,)),
                     code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute, force=force)


def read_scene_gt(ref: ArtifactRef) -> list[tuple[int, int, shapely.Geometry]]:
    table = read_table(ref.file(SCENE_GT_FILE))
    geoms = to_shapely(table)
    return list(zip(table.column("class_id").to_pylist(), table.column("gt_track_id").to_pylist(), geoms))


def read_gmn(ref: ArtifactRef) -> tuple[pa.Table, pa.Table]:
    """(elements, sources) of a scene's GMN GT (`histrackmap.city.scene_gt.fold_gmn` folds them)."""
    return read_table(ref.file(GMN_GT_FILE)), read_table(ref.file(SOURCES_FILE))


def read_gap_records(ref: ArtifactRef) -> list[GapRecords]:
    table = read_table(ref.file(RECORDS_FILE))
    thresholds = tuple(ref.meta["thresholds"])
    classes = table.column("class_id").to_numpy()
    tp = np.array(table.column("tp").to_pylist(), dtype=np.float64).reshape(-1, len(thresholds))
    fp = np.array(table.column("fp").to_pylist(), dtype=np.float64).reshape(-1, len(thresholds))
    score = table.column("score").to_numpy()
    return [GapRecords(thresholds, score[classes == c], tp[classes == c], fp[classes == c], int(ref.meta["n_gt"][c]))
            for c in range(len(MapClass))]
