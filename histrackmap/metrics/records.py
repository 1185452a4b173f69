"""Per-prediction match records: what every metric stores so that pooling is exact.

A metric's result for a set of scenes is a function of its records only: AP over scenes {a, b}
is the AP of the concatenated records of a and b (with the summed GT counts). Records keep their
order (scene, frame, input row), which decides ties in score.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from histrackmap.metrics.ap import ap_from_records, mean_defined
from histrackmap.types import MapClass


@dataclass(frozen=True, eq=False)
class ClassRecords:
    """Match records of one class under one metric.

    `tp[i, t]`: GT instances prediction i matched at threshold t (0/1, or a count for G-mAP);
    `fp[i, t]`: 1 where it is a false positive there. `frame_index` is -1 for scene-level (G-mAP)
    records; `source_index` is the row in the scene's predictions table, or the global map's
    instance id.
    """

    thresholds: tuple[float, ...]
    n_gt: int
    score: NDArray[np.float64]
    tp: NDArray[np.float64]
    fp: NDArray[np.float64]
    frame_index: NDArray[np.int32]
    source_index: NDArray[np.int64]

    def __post_init__(self) -> None:
        n = len(self.score)
        width = len(self.thresholds)
        if self.tp.shape != (n, width) or self.fp.shape != (n, width):
            raise ValueError(f"tp / fp must be ({n}, {width}), got {self.tp.shape} / {self.fp.shape}")
        if len(self.frame_index) != n or len(self.source_index) != n:
            raise ValueError("frame_index and source_index need one entry per record")
        if self.n_gt < 0:
            raise ValueError(f"n_gt must be >= 0, got {self.n_gt}")

    @classmethod
    def build(cls, thresholds: tuple[float, ...], n_gt: int, score, tp, fp, frame_index, source_index  # noqa: ANN001
              ) -> "ClassRecords":
        width = len(thresholds)
        return cls(
            thresholds=tuple(float(t) for t in thresholds), n_gt=int(n_gt),
            score=np.asarray(score, dtype=np.float64).reshape(-1),
            tp=np.asarray(tp, dtype=np.float64).reshape(-1, width),
            fp=np.asarray(fp, dtype=np.float64).reshape(-1, width),
            frame_index=np.asarray(frame_index, dtype=np.int32).reshape(-1),
            source_index=np.asarray(source_index, dtype=np.int64).reshape(-1),
        )

    @classmethod
    def empty(cls, thresholds: tuple[float, ...], n_gt: int = 0) -> "ClassRecords":
        return cls.build(thresholds, n_gt, [], np.zeros((0, len(thresholds))), np.zeros((0, len(thresholds))), [], [])

    def __len__(self) -> int:
        return len(self.score)

    def ap_per_threshold(self) -> list[float | None]:
        """AP at each threshold (None for every threshold when the class has no GT)."""
        return [ap_from_records(self.score, self.tp[:, t], self.fp[:, t], self.n_gt)
                for t in range(len(self.thresholds))]

    def ap(self) -> float | None:
        """Mean AP over the thresholds (None without GT)."""
        return mean_defined(self.ap_per_threshold()) if self.n_gt > 0 else None

    @staticmethod
    def concatenate(parts: list["ClassRecords"]) -> "ClassRecords":
        if not parts:
            raise ValueError("nothing to concatenate")
        thresholds = parts[0].thresholds
        if any(p.thresholds != thresholds for p in parts):
            raise ValueError(f"records with different thresholds cannot be pooled: {[p.thresholds for p in parts]}")
        return ClassRecords.build(
            thresholds, sum(p.n_gt for p in parts),
            np.concatenate([p.score for p in parts]), np.concatenate([p.tp for p in parts]),
            np.concatenate([p.fp for p in parts]), np.concatenate([p.frame_index for p in parts]),
            np.concatenate([p.source_index for p in parts]),
        )


@dataclass(frozen=True, eq=False)
class MetricRecords:
    """One metric's records for the three classes (index = class id)."""

    metric: str
    classes: tuple[ClassRecords, ClassRecords, ClassRecords]

    def __post_init__(self) -> None:
        if len(self.classes) != len(MapClass):
            raise ValueError(f"{self.metric}: need records for {len(MapClass)} classes, got {len(self.classes)}")

    def class_aps(self) -> dict[str, float | None]:
        return {MapClass(c).label: rec.ap() for c, rec in enumerate(self.classes)}

    def mean_ap(self) -> float | None:
        """Mean over the classes that have ground truth."""
        return mean_defined(list(self.class_aps().values()))

    def summary(self) -> dict:
        """Fractions: per class AP per threshold, AP, counts; and the class mean."""
        classes = {}
        for c, rec in enumerate(self.classes):
            per_threshold = rec.ap_per_threshold()
            classes[MapClass(c).label] = {
                "AP": rec.ap(), "n_gt": rec.n_gt, "n_pred": len(rec),
                "AP_at": {f"{t:g}": ap for t, ap in zip(rec.thresholds, per_threshold)},
            }
        return {"mean": self.mean_ap(), "classes": classes}

    @staticmethod
    def concatenate(parts: list["MetricRecords"]) -> "MetricRecords":
        metric = parts[0].metric
        if any(p.metric != metric for p in parts):
            raise ValueError("cannot pool records of different metrics")
        return MetricRecords(metric, tuple(  # type: ignore[arg-type]
            ClassRecords.concatenate([p.classes[c] for p in parts]) for c in range(len(MapClass))))


RECORD_SCHEMA = pa.schema([
    ("metric", pa.string()),
    ("class_id", pa.int8()),
    ("frame_index", pa.int32()),
    ("source_index", pa.int64()),
    ("score", pa.float64()),
    ("tp", pa.list_(pa.float64())),
    ("fp", pa.list_(pa.float64())),
])


def records_to_arrow(metrics: dict[str, MetricRecords]) -> pa.Table:
    """All records of a scene as one table (one row per prediction per metric and class)."""
    batches = []
    for name, records in metrics.items():
        for c, rec in enumerate(records.classes):
            n, width = rec.tp.shape
            offsets = pa.array(np.arange(n + 1, dtype=np.int32) * width)
            batches.append(pa.table({
                "metric": pa.array([name] * n, pa.string()),
                "class_id": pa.array(np.full(n, c, dtype=np.int8)),
                "frame_index": pa.array(rec.frame_index),
                "source_index": pa.array(rec.source_index),
                "score": pa.array(rec.score),
                "tp": pa.ListArray.from_arrays(offsets, pa.array(rec.tp.reshape(-1))),
                "fp": pa.ListArray.from_arrays(offsets, pa.array(rec.fp.reshape(-1))),
            }, schema=RECORD_SCHEMA))
    if not batches:
        return RECORD_SCHEMA.empty_table()
    return pa.concat_tables(batches)


def records_from_arrow(table: pa.Table, layout: dict[str, list[dict]]) -> dict[str, MetricRecords]:
    """Inverse of `records_to_arrow`; `layout[metric][class]` gives `thresholds` and `n_gt`."""
    metric_col = table.column("metric").to_numpy(zero_copy_only=False)
    class_col = table.column("class_id").to_numpy()
    out: dict[str, MetricRecords] = {}
    for name, per_class in layout.items():
        parts = []
        for c, info in enumerate(per_class):
            thresholds = tuple(info["thresholds"])
            rows = np.flatnonzero((metric_col == name) & (class_col == c))
            sub = table.take(pa.array(rows))
            width = len(thresholds)
            tp = sub.column("tp").combine_chunks().flatten().to_numpy() if len(rows) else np.zeros(0)
            fp = sub.column("fp").combine_chunks().flatten().to_numpy() if len(rows) else np.zeros(0)
            parts.append(ClassRecords.build(
                thresholds, int(info["n_gt"]), sub.column("score").to_numpy(), tp.reshape(-1, width),
                fp.reshape(-1, width), sub.column("frame_index").to_numpy(), sub.column("source_index").to_numpy(),
            ))
        out[name] = MetricRecords(name, tuple(parts))  # type: ignore[arg-type]
    return out
