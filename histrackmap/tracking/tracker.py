"""`HistoryMapTracker`: the per-scene state of docs/model.md steps 3-5, without the network.

One frame, in order (`step` = `begin_frame` + `associate_and_update`):

1. **Warp.** Every history map (and every track's stored polyline) moves from the previous local
   frame into this one with `inv(local2global_t) @ local2global_{t-1}` (optionally perturbed by
   seeded pose noise), bilinear, one `cv2.warpAffine` over all maps.
2. **Valid cells.** `valid_i = Warp(M_i) > tau_map` (what the model's prior fusion samples); the
   association cells are `Warp(M_i) > tau_assoc` (the valid cells unless `tau_assoc` is set).
3. **Decay.** `M_i <- lambda * Warp(M_i)`.
4. **Associate.** Predictions that carry a model track id follow that id (a live track with that id
   continues, else one starts; the model's own track decisions are kept). The others are matched per
   class to the tracker's own tracks by Hungarian assignment on the overlap
   `|assoc_i & Raster(P_j)| / min(|assoc_i|, |Raster(P_j)|)` (overlap coefficient), computed as one matrix product of flattened masks;
   pairs under `min_overlap` do not match, and among the others the assignment maximises the sum
   of `overlap * S_j`, so of two predictions on one track the higher score wins unless its overlap
   is much smaller.
5. **Update.** A match with `S >= tau_track` continues the track: `M_i = max(M_i, Raster(P_j) * S_j)`.
   A match with `S < tau_track` is the track's last observation: the prediction gets the track's id,
   the track ends. An unmatched prediction with `S >= tau_det` starts a track (`M = Raster(P) * S`,
   new id). Tracks nobody matched end (with `max_missed_frames` > 0, the tracker's own tracks live on
   unmatched for up to that many consecutive frames, maps decaying). Ended tracks' maps are removed.

Track ids are per scene: 0, 1, 2, ... for tracks the tracker starts, above every model id it has seen
(`id_floor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.optimize import linear_sum_assignment

from histrackmap.geometry.polyline import resample_polylines
from histrackmap.geometry.raster import rasterize_polylines_flat
from histrackmap.geometry.se3 import inverse_se3, planar_pose_noise, transform_points_2d
from histrackmap.tracking.config import TrackerConfig
from histrackmap.tracking.history_maps import HistoryMaps
from histrackmap.types import MapClass

NO_TRACK = -1
"""Track id value meaning "none" in the integer arrays of this module (null in tables)."""


@dataclass(frozen=True)
class FramePredictions:
    """One frame's predictions as arrays. Polyline j is `flat_xy[offsets[j]:offsets[j + 1]]`."""

    flat_xy: NDArray[np.float64]
    offsets: NDArray[np.int64]
    class_ids: NDArray[np.int8]
    scores: NDArray[np.float32]
    model_track_ids: NDArray[np.int64]  # NO_TRACK where the model gave none

    def __post_init__(self) -> None:
        count = len(self.offsets) - 1
        for name in ("class_ids", "scores", "model_track_ids"):
            if len(getattr(self, name)) != count:
                raise ValueError(f"FramePredictions.{name} has {len(getattr(self, name))} rows, expected {count}")

    def __len__(self) -> int:
        return len(self.offsets) - 1


@dataclass(frozen=True)
class TrackView:
    """A read-only snapshot of one live track."""

    track_id: int
    class_id: int
    polyline_xy: NDArray[np.float64]  # (num_points, 2), current local frame
    scores: tuple[float, ...]
    first_frame: int
    from_model: bool


class HistoryMapTracker:
    """Tracks map elements over one scene's frames with instance-level history maps."""

    def __init__(self, config: TrackerConfig, *, rng_seed: int | list[int] | None = None, id_floor: int = 0) -> None:
        self.config = config
        self.maps = HistoryMaps(config.grid)
        self._rng = np.random.default_rng(config.seed if rng_seed is None else rng_seed)
        self._next_id = int(id_floor)
        self._local2global_prev: NDArray[np.float64] | None = None
        self._frame = -1
        self._valid_flat: NDArray[np.bool_] | None = None  # (H*W, capacity), this frame
        self._assoc_flat: NDArray[np.bool_] | None = None
        # Per-track arrays, index-aligned; `_slots` says where each track's map is.
        self._ids = np.zeros(0, dtype=np.int64)
        self._slots = np.zeros(0, dtype=np.int64)
        self._classes = np.zeros(0, dtype=np.int8)
        self._from_model = np.zeros(0, dtype=bool)
        self._first_frame = np.zeros(0, dtype=np.int64)
        self._missed = np.zeros(0, dtype=np.int64)  # consecutive unmatched frames
        self._polylines = np.zeros((0, config.num_points, 2))
        self._scores: list[list[float]] = []

    # ---- state -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._ids)

    @property
    def track_ids(self) -> NDArray[np.int64]:
        return self._ids.copy()

    def history_maps(self) -> NDArray[np.float32]:
        """`(N, H, W)` history maps of the live tracks, in `track_ids` order."""
        return self.maps.gather(self._slots)

    def tracks(self) -> list[TrackView]:
        return [TrackView(int(self._ids[k]), int(self._classes[k]), self._polylines[k].copy(),
                          tuple(self._scores[k]), int(self._first_frame[k]), bool(self._from_model[k]))
                for k in range(len(self))]

    def valid_maps(self) -> NDArray[np.bool_]:
        """`(N, H, W)` valid cells (`Warp(M) > tau_map`) of this frame, in `track_ids` order.

        Defined between `begin_frame` and `associate_and_update` (what the model's prior fusion uses).
        """
        if self._valid_flat is None:
            raise RuntimeError("valid_maps() is defined between begin_frame() and associate_and_update()")
        valid = self._valid_flat[:, self._slots]
        return np.ascontiguousarray(np.moveaxis(valid.reshape(*self.config.grid.shape, len(self)), 2, 0))

    # ---- one frame ---------------------------------------------------------------------------
    def step(self, local2global: NDArray[np.float64], predictions: FramePredictions) -> NDArray[np.int64]:
        """Process one frame; returns the track id of every prediction (NO_TRACK: none)."""
        self.begin_frame(local2global)
        return self.associate_and_update(predictions)

    def begin_frame(self, local2global: NDArray[np.float64]) -> None:
        """Warp every map and polyline into this frame, take the valid cells, decay."""
        local2global = np.asarray(local2global, dtype=np.float64)
        self._frame += 1
        if self._local2global_prev is not None and len(self):
            motion = inverse_se3(local2global) @ self._local2global_prev
            if self.config.has_pose_noise:
                motion = motion @ self._pose_noise()
            self.maps.warp(motion)
            self._polylines = transform_points_2d(motion, self._polylines)
        self._local2global_prev = local2global
        self._valid_flat = self.maps.above(self.config.tau_map)
        threshold = self.config.association_threshold
        self._assoc_flat = self._valid_flat if threshold == self.config.tau_map else self.maps.above(threshold)
        self.maps.decay(self.config.decay_lambda)

    def associate_and_update(self, predictions: FramePredictions) -> NDArray[np.int64]:
        if self._valid_flat is None:
            raise RuntimeError("call begin_frame() before associate_and_update()")
        config = self.config
        count = len(predictions)
        assigned = np.full(count, NO_TRACK, dtype=np.int64)
        cells = _RasterCells.draw(config, predictions)
        scores = predictions.scores.astype(np.float32)
        match_track = np.full(count, -1, dtype=np.int64)  # index into the live tracks

        has_model_id = predictions.model_track_ids != NO_TRACK
        if has_model_id.any():
            self._match_model_ids(predictions.model_track_ids, has_model_id, match_track)
        free_rows = np.flatnonzero(~has_model_id)
        if len(free_rows) and (~self._from_model).any():
            self._match_by_overlap(free_rows, predictions.class_ids, scores, cells, match_track)

        matched_rows = np.flatnonzero(match_track >= 0)
        matched_tracks = match_track[matched_rows]
        assigned[matched_rows] = self._ids[matched_tracks]
        # Model-id tracks continue whatever their score; the tracker's own need S >= tau_track.
        continues = self._from_model[matched_tracks] | (scores[matched_rows] >= config.tau_track)
        cont_rows, cont_tracks = matched_rows[continues], matched_tracks[continues]
        self._draw(cells, cont_rows, self._slots[cont_tracks], scores)
        if len(cont_rows):
            for row, track in zip(cont_rows.tolist(), cont_tracks.tolist()):
                self._scores[track].append(float(scores[row]))

        unmatched = match_track < 0
        born_model = np.flatnonzero(unmatched & has_model_id)
        born_free = np.flatnonzero(unmatched & ~has_model_id & (scores >= config.tau_det))
        born_rows = np.concatenate([born_model, born_free])
        born_ids = np.concatenate([
            predictions.model_track_ids[born_model],
            np.arange(self._next_id, self._next_id + len(born_free), dtype=np.int64),
        ])
        self._next_id += len(born_free)
        assigned[born_rows] = born_ids

        unmatched_tracks = np.setdiff1d(np.arange(len(self)), matched_tracks)
        grace = unmatched_tracks[~self._from_model[unmatched_tracks]
                                 & (self._missed[unmatched_tracks] < config.max_missed_frames)]
        self._missed[cont_tracks] = 0
        self._missed[grace] += 1
        keep = np.sort(np.concatenate([cont_tracks, grace]))
        ended = np.setdiff1d(np.arange(len(self)), keep)
        self.maps.release(self._slots[ended])
        born_slots = self.maps.allocate(len(born_rows))
        self._draw(cells, born_rows, born_slots, scores)
        # One batched resampling for every polyline the tracks keep: continued, then born.
        lines = self._resample(predictions, np.concatenate([cont_rows, born_rows]))
        self._polylines[cont_tracks] = lines[:len(cont_rows)]
        self._rebuild(keep, born_rows, born_ids, born_slots, has_model_id[born_rows], lines[len(cont_rows):],
                      predictions, scores)
        self._valid_flat = self._assoc_flat = None
        return assigned

    # ---- association -------------------------------------------------------------------------
    def _match_model_ids(self, model_ids: NDArray[np.int64], has_model_id: NDArray[np.bool_],
                         match_track: NDArray[np.int64]) -> None:
        rows = np.flatnonzero(has_model_id)
        ids = model_ids[rows]
        unique_ids, first = np.unique(ids, return_index=True)
        if len(unique_ids) != len(ids):
            duplicate = int(ids[np.setdiff1d(np.arange(len(ids)), first)[0]])
            raise ValueError(f"frame {self._frame}: model track id {duplicate} appears on two predictions")
        self._next_id = max(self._next_id, int(ids.max()) + 1)
        live = np.flatnonzero(self._from_model)
        if len(live) == 0:
            return
        order = np.argsort(self._ids[live])
        live_sorted = self._ids[live][order]
        pos = np.clip(np.searchsorted(live_sorted, ids), 0, len(live_sorted) - 1)
        found = live_sorted[pos] == ids
        match_track[rows[found]] = live[order][pos[found]]

    def _match_by_overlap(self, rows: NDArray[np.int64], class_ids: NDArray[np.int8], scores: NDArray[np.float32],
                          cells: "_RasterCells", match_track: NDArray[np.int64]) -> None:
        own = ~self._from_model
        # Overlap of every prediction with every slot: sparse raster (P x HW) @ dense cells (HW x cap).
        assoc = self._assoc_flat.astype(np.float32)
        hits = cells.matrix() @ assoc  # (P, capacity) cell counts
        track_area = np.ones(len(assoc), dtype=np.float32) @ assoc  # (capacity,) cells per slot (BLAS gemv)
        # Overlap coefficient |A & B| / min(|A|, |B|): a short stub matches the line it grows into.
        smaller = np.minimum(cells.area[:, None], track_area[None, :])
        fraction = hits / np.maximum(smaller, 1).astype(np.float32)
        for class_id in np.unique(class_ids[rows]):
            pred_rows = rows[class_ids[rows] == class_id]
            tracks = np.flatnonzero(own & (self._classes == class_id))
            if len(tracks) == 0:
                continue
            overlap = fraction[np.ix_(pred_rows, self._slots[tracks])]
            allowed = overlap >= self.config.min_overlap
            # Only allowed pairs carry weight (scores may be 0, so a pair's weight alone cannot say it).
            weight = np.where(allowed, overlap * np.maximum(scores[pred_rows, None], 1e-6), 0.0)
            pred_index, track_index = linear_sum_assignment(weight, maximize=True)
            good = allowed[pred_index, track_index]
            match_track[pred_rows[pred_index[good]]] = tracks[track_index[good]]

    # ---- bookkeeping -------------------------------------------------------------------------
    def _draw(self, cells: "_RasterCells", rows: NDArray[np.int64], slots: NDArray[np.int64],
              scores: NDArray[np.float32]) -> None:
        """`M[slot] = max(M[slot], Raster(P_row) * S_row)` for each (row, slot) pair."""
        if len(rows) == 0:
            return
        flat_cells, owner = cells.entries(rows)
        self.maps.max_update(flat_cells, slots[owner], scores[rows][owner])

    def _resample(self, predictions: FramePredictions, rows: NDArray[np.int64]) -> NDArray[np.float64]:
        """The rows' polylines as `num_points` points: kept as given when they have that many (a
        model's output), else resampled evenly by arc length."""
        n_points = self.config.num_points
        out = np.zeros((len(rows), n_points, 2))
        if len(rows) == 0:
            return out
        off = predictions.offsets
        counts = off[rows + 1] - off[rows]
        exact = counts == n_points
        out[exact] = predictions.flat_xy[off[rows[exact]][:, None] + np.arange(n_points)]
        others = rows[~exact]
        if len(others):
            out[~exact] = resample_polylines([predictions.flat_xy[off[r]:off[r + 1]] for r in others.tolist()],
                                             n_points)
        return out

    def _rebuild(self, keep: NDArray[np.int64], born_rows: NDArray[np.int64], born_ids: NDArray[np.int64],
                 born_slots: NDArray[np.int64], born_from_model: NDArray[np.bool_], born_lines: NDArray[np.float64],
                 predictions: FramePredictions, scores: NDArray[np.float32]) -> None:
        self._ids = np.concatenate([self._ids[keep], born_ids])
        self._slots = np.concatenate([self._slots[keep], born_slots])
        self._classes = np.concatenate([self._classes[keep], predictions.class_ids[born_rows].astype(np.int8)])
        self._from_model = np.concatenate([self._from_model[keep], born_from_model])
        self._first_frame = np.concatenate([self._first_frame[keep], np.full(len(born_rows), self._frame)])
        self._missed = np.concatenate([self._missed[keep], np.zeros(len(born_rows), dtype=np.int64)])
        self._polylines = np.concatenate([self._polylines[keep], born_lines])
        self._scores = [self._scores[k] for k in keep.tolist()] + [[float(scores[r])] for r in born_rows.tolist()]
        packed = self.maps.compact(self._slots)
        if packed is not None:
            self._slots = packed

    def _pose_noise(self) -> NDArray[np.float64]:
        return planar_pose_noise(self._rng, self.config.pose_noise_t_m, self.config.pose_noise_r_rad)


@dataclass(frozen=True)
class _RasterCells:
    """The cells of each prediction's raster, CSR-style: row j's cells are `cells[indptr[j]:indptr[j+1]]`."""

    cells: NDArray[np.int64]
    indptr: NDArray[np.int64]
    num_cells: int

    @classmethod
    def draw(cls, config: TrackerConfig, predictions: FramePredictions) -> "_RasterCells":
        grid = config.grid
        rasters = rasterize_polylines_flat(
            grid, predictions.flat_xy, predictions.offsets, thickness_px=config.raster_thickness_px,
            closed=predictions.class_ids == int(MapClass.PED_CROSSING))
        flat_index = np.flatnonzero(rasters.view(bool))
        owner = flat_index // grid.num_cells
        indptr = np.searchsorted(owner, np.arange(len(predictions) + 1)).astype(np.int64)
        return cls(flat_index - owner * grid.num_cells, indptr, grid.num_cells)

    @property
    def area(self) -> NDArray[np.int64]:
        return np.diff(self.indptr)

    def matrix(self) -> sparse.csr_matrix:
        data = np.ones(len(self.cells), dtype=np.float32)
        return sparse.csr_matrix((data, self.cells, self.indptr), shape=(len(self.indptr) - 1, self.num_cells))

    def entries(self, rows: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Cells of the given rows, concatenated, and for each the position in `rows` it came from."""
        counts = self.area[rows]
        return self.cells[range_index(self.indptr[rows], counts)], np.repeat(np.arange(len(rows)), counts)


def range_index(starts: NDArray[np.int64], counts: NDArray[np.int64]) -> NDArray[np.int64]:
    """`[starts[0], ..., starts[0] + counts[0] - 1, starts[1], ...]`: the positions of several CSR rows
    (`starts` = their first entries, `counts` = their lengths) in one flat index, without a Python loop."""
    return np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(counts.sum())
