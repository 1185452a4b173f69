"""`merge_scene`: a scene's tracked predictions -> its `global_map` table (data_specs.global_map).

Per (class, track): every frame's polyline is moved to the scene's global frame with the frame's
`local2global`; ped crossings become the convex hull of all points (`crossings`), dividers and
boundaries are stitched into pieces (`lines`). One output row per merged piece.

Row fields:
- `instance_id`: 0, 1, 2, ... over the rows in the order (class_id, track_id, piece), pieces of a
  track in the order they were started. It is a row number, not a track id: a track with several
  pieces has several consecutive ids.
- `score`: mean over the track's frames of the track's score in that frame (its highest, if the
  track has two observations in one frame); all pieces of a track share it.
- `n_frames`, `first_frame`, `last_frame`: the frames whose observations went into (or were
  absorbed by) this piece; ped crossings use all frames of the track.
"""

from __future__ import annotations

import logging

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import shapely
from numpy.typing import NDArray

import data_specs.frames
import data_specs.predictions
from data_specs import global_map
from data_specs.common import ContractError, points_to_numpy, poses_to_numpy
from histrackmap.geometry.se3 import transform_points_2d
from histrackmap.merge.config import MergeConfig
from histrackmap.merge.crossings import merge_crossing_track
from histrackmap.merge.geoparquet import with_geo_metadata
from histrackmap.merge.lines import BUFFER_QUAD_SEGS, merge_line_track
from histrackmap.types import MapClass

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


def global_frame_name(dataset: str, location: str) -> str:
    """Name of a scene's global frame as written in the GeoParquet `geo` metadata."""
    frame = "city frame" if dataset == "av2" else "map frame"
    return f"{dataset} {frame} ({location})" if location else f"{dataset} {frame}"


def _scene_of(frames: pa.Table) -> tuple[str, str, str]:
    if frames.num_rows == 0:
        raise ContractError("frames", None, "scene_id", None, "no frames: merge needs the scene's poses")
    dataset = frames.column("dataset").unique().to_pylist()
    scene = frames.column("scene_id").unique().to_pylist()
    if len(dataset) != 1 or len(scene) != 1:
        raise ContractError("frames", None, "scene_id", None, f"merge takes one scene per call, got {scene}")
    location = frames.column("location")[0].as_py() or ""
    return dataset[0], scene[0], location


def _check_predictions(predictions: pa.Table, dataset: str, scene_id: str, frame_index: NDArray[np.int64],
                       known_frames: NDArray[np.int64]) -> None:
    source = f"scene {scene_id}"
    scenes = predictions.column("scene_id").to_numpy(zero_copy_only=False)
    datasets = predictions.column("dataset").to_numpy(zero_copy_only=False)
    other = (scenes != scene_id) | (datasets != dataset)
    if other.any():
        row = int(np.flatnonzero(other)[0])
        raise ContractError("predictions", source, "scene_id", row,
                            f"row of {datasets[row]}/{scenes[row]}, not of the frames' scene {dataset}/{scene_id}")
    unknown = ~np.isin(frame_index, known_frames)
    if unknown.any():
        row = int(np.flatnonzero(unknown)[0])
        raise ContractError("predictions", source, "frame_index", row,
                            f"frame {frame_index[row]} is not in the scene's frames")


def _to_global(predictions: pa.Table, frames: pa.Table) -> tuple[FloatArray, NDArray[np.int64]]:
    """Every prediction's points in the global frame: flat (P, 2) points and (N + 1,) row offsets."""
    flat, offsets = points_to_numpy(predictions.column("points"))
    owner_frame = np.repeat(predictions.column("frame_index").to_numpy().astype(np.int64), np.diff(offsets))
    poses = poses_to_numpy(frames.column("local2global"))
    out = np.empty_like(flat)
    for index, global_SE3_local in zip(frames.column("frame_index").to_numpy(), poses):
        mask = owner_frame == index
        if mask.any():
            out[mask] = transform_points_2d(global_SE3_local, flat[mask])
    return out, offsets


def _track_score(frame_index: NDArray[np.int64], score: NDArray[np.float32]) -> float:
    """Mean over the track's frames of its best score in that frame."""
    order = np.lexsort((-score, frame_index))
    frame_sorted = frame_index[order]
    first = np.concatenate([[True], frame_sorted[1:] != frame_sorted[:-1]])
    return float(score[order][first].mean())


def merge_scene(frames: pa.Table, predictions: pa.Table, config: MergeConfig = MergeConfig()) -> pa.Table:
    """Merge one scene's tracked predictions into its `global_map` table (global frame, WKB).

    Only rows with a `track_id` are merged: a null id marks an untracked detection (it counts for
    mAP, not for the global map). The table carries the GeoParquet `geo` metadata (frame named by
    `global_frame_name`) so it validates as written.
    """
    frames = data_specs.frames.validate(frames)
    dataset, scene_id, location = _scene_of(frames)
    frame_name = global_frame_name(dataset, location)
    predictions = data_specs.predictions.validate(predictions, source=f"scene {scene_id}")
    predictions = predictions.filter(pc.is_valid(predictions.column("track_id")))
    frame_index = predictions.column("frame_index").to_numpy().astype(np.int64)
    _check_predictions(predictions, dataset, scene_id, frame_index,
                       frames.column("frame_index").to_numpy().astype(np.int64))
    if predictions.num_rows == 0:
        return _table([], dataset, scene_id, frame_name)

    flat, offsets = _to_global(predictions, frames)
    polylines = np.split(flat, offsets[1:-1])
    class_id = predictions.column("class_id").to_numpy().astype(np.int64)
    track_id = predictions.column("track_id").to_numpy().astype(np.int64)
    score = predictions.column("score").to_numpy().astype(np.float64)
    step = np.diff(flat, axis=0)
    step_len = np.sqrt(np.einsum("ij,ij->i", step, step))
    cum = np.concatenate([[0.0], np.cumsum(step_len)])
    lengths = cum[offsets[1:] - 1] - cum[offsets[:-1]]
    is_line = (class_id != MapClass.PED_CROSSING) & (lengths > 0)
    buffers = np.full(len(polylines), None, dtype=object)
    if is_line.any():  # every line observation buffered in one vectorised GEOS call
        owner = np.repeat(np.arange(len(polylines)), np.diff(offsets))
        keep = is_line[owner]
        line_number = np.cumsum(is_line) - 1  # indices must run 0, 1, 2, ...
        lines = shapely.linestrings(flat[keep], indices=line_number[owner[keep]])
        buffers[is_line] = shapely.buffer(lines, config.buffer_m, quad_segs=BUFFER_QUAD_SEGS)

    rows: list[dict] = []
    # Stable order: class, track, then frame (rows of one frame in input order).
    order = np.lexsort((np.arange(len(class_id)), frame_index, track_id, class_id))
    keys = np.stack([class_id[order], track_id[order]], axis=1)
    starts = np.flatnonzero(np.concatenate([[True], np.any(keys[1:] != keys[:-1], axis=1)]))
    for group in np.split(order, starts[1:]):
        cls, track = int(class_id[group[0]]), int(track_id[group[0]])
        track_score = _track_score(frame_index[group], score[group])
        if cls == MapClass.PED_CROSSING:
            polygon = merge_crossing_track([polylines[i] for i in group], config)
            if polygon is not None:
                frames_of_track = frame_index[group]
                rows.append(_row(cls, track_score, frames_of_track, polygon))
            continue
        usable = group[is_line[group]]
        if len(usable) < len(group):
            logger.debug("scene %s track %d: %d zero-length observations skipped", scene_id, track, len(group) - len(usable))
        if len(usable) == 0:
            continue
        pieces = merge_line_track([polylines[i] for i in usable], frame_index[usable].tolist(), buffers[usable],
                                  boundary=cls == MapClass.BOUNDARY, config=config)
        for piece in pieces:
            line = shapely.linestrings(piece.coords[:, :2])
            if config.simplify_m > 0:
                line = shapely.simplify(line, config.simplify_m, preserve_topology=True)
            if line.length <= 0:
                continue
            rows.append(_row(cls, track_score, np.fromiter(piece.frames, dtype=np.int64), line))
    if config.dedup_across_tracks:
        rows = _dedup(rows, config)
    return _table(rows, dataset, scene_id, frame_name)


def _row(class_id: int, score: float, frames_of_piece: NDArray[np.int64], geometry: shapely.Geometry) -> dict:
    return {"class_id": class_id, "score": score, "n_frames": len(np.unique(frames_of_piece)),
            "first_frame": int(frames_of_piece.min()), "last_frame": int(frames_of_piece.max()), "geometry": geometry}


def _dedup(rows: list[dict], config: MergeConfig) -> list[dict]:
    """Optional cross-track de-duplication: longer (larger) first, drop what is already covered."""
    kept: list[dict] = []
    for cls in sorted({row["class_id"] for row in rows}):
        of_class = [row for row in rows if row["class_id"] == cls]
        size = [row["geometry"].area if cls == MapClass.PED_CROSSING else row["geometry"].length for row in of_class]
        covered_by: shapely.Geometry | None = None
        survivors = []
        for index in sorted(range(len(of_class)), key=lambda i: -size[i]):  # stable: ties keep row order
            buffered = shapely.buffer(of_class[index]["geometry"], config.dedup_buffer_m)
            if covered_by is not None:
                fraction = shapely.area(shapely.intersection(buffered, covered_by)) / shapely.area(buffered)
                if fraction > config.dedup_covered:
                    continue
            covered_by = buffered if covered_by is None else shapely.union(covered_by, buffered)
            survivors.append(index)
        kept.extend(of_class[i] for i in sorted(survivors))
    return kept


def _table(rows: list[dict], dataset: str, scene_id: str, frame_name: str) -> pa.Table:
    geometries = np.array([row["geometry"] for row in rows], dtype=object)
    table = pa.table({
        "dataset": pa.array([dataset] * len(rows), pa.string()),
        "scene_id": pa.array([scene_id] * len(rows), pa.string()),
        "instance_id": pa.array(np.arange(len(rows), dtype=np.int64)),
        "class_id": pa.array([row["class_id"] for row in rows], pa.int8()),
        "score": pa.array([row["score"] for row in rows], pa.float32()),
        "n_frames": pa.array([row["n_frames"] for row in rows], pa.int32()),
        "first_frame": pa.array([row["first_frame"] for row in rows], pa.int32()),
        "last_frame": pa.array([row["last_frame"] for row in rows], pa.int32()),
        "geometry": pa.array(list(shapely.to_wkb(geometries)) if len(rows) else [], pa.binary()),
    }, schema=global_map.SCHEMA)
    return with_geo_metadata(table, frame_name)
