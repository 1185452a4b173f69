"""mAP, C-mAP and G-mAP, per scene and pooled (docs/metrics.md).

    metrics = evaluate_scene(frames, gt_instances, predictions, global_map, MetricsConfig())
    write_scene_metrics(metrics, folder); metrics = read_scene_metrics(folder)
    summary = pool([metrics_a, metrics_b])     # pooled over match records, not a mean of means

Modules: config (thresholds, knobs), chamfer (nearest GT by chamfer distance), ap (AP
integration), records (match records), vector (mAP, C-mAP), raster_global + gmap (G-mAP), scene
(evaluate_scene, artifact, pooling), track_ids (GT / prediction track ids, AV2 helper's).
"""

from histrackmap.metrics.config import MetricsConfig, MetricsError, chamfer_thresholds
from histrackmap.metrics.records import ClassRecords, MetricRecords
from histrackmap.metrics.scene import (
    SceneMetrics, Summary, evaluate_scene, pool, read_scene_metrics, scene_report_metrics, write_scene_metrics,
)

__all__ = [
    "ClassRecords", "MetricRecords", "MetricsConfig", "MetricsError", "SceneMetrics", "Summary",
    "chamfer_thresholds", "evaluate_scene", "pool", "read_scene_metrics", "scene_report_metrics",
    "write_scene_metrics",
]
