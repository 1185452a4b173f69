"""Pipeline stages, one module each (docs/pipeline.md, "Stages").

Every stage is a pure function: an `ArtifactStore`, the input `ArtifactRef`s and a frozen config in,
one `ArtifactRef` out. Only these small references travel between Dask tasks; each stage reads its
inputs from the store and writes its outputs into it.

  index      dataset root, kind, split   -> scenes.parquet
  extract    one scene of the dataset    -> frames.parquet, gt_instances.parquet
  gt_tracks  extract                     -> gt_instances.parquet (gt_track_id filled)
  predict    extract (+ gt_tracks)       -> predictions.parquet (track ids and scores)
  merge      predict + extract           -> global_map.parquet (GeoParquet)
  evaluate   gt_tracks, predict, merge   -> scene_metrics, global_gt.parquet, gmap_matches.parquet
  render     extract, merge, evaluate    -> global_map.png (GT overlay), scene_view.json
  gap        extract, gt_tracks, merge   -> scene_gt.parquet (vector GT), gap_records.parquet (GlobalMapNet's GAP)
  city       a location's extract, gt_tracks, merge (all its scenes) -> city_fold steps, then the city
             map scored and published (city_map.parquet / .gpkg / .png, city_metrics.json)
  report     every evaluate and render (and city) -> scene_report.parquet, summary.json, report.html
             (and city_report.parquet)
  demo_data  generator version + seed    -> the synthetic nuScenes and AV2 datasets
  train      extract + gt_tracks of a split -> model.safetensors (+ sidecar), learning.json
"""

STAGE_ORDER = ("index", "extract", "gt_tracks", "predict", "merge", "evaluate", "render", "gap", "city_fold", "city", "report")
"""Stages of a build, upstream first; each depends only on stages before it."""

DOWNSTREAM: dict[str, frozenset[str]] = {
    "demo_data": frozenset(STAGE_ORDER),
    "index": frozenset(STAGE_ORDER[1:]),
    "extract": frozenset({"gap", "gt_tracks", "predict", "merge", "evaluate", "render", "city_fold", "city", "report"}),
    "gt_tracks": frozenset({"gap", "predict", "evaluate", "render", "city_fold", "city", "report"}),  # simulate reads the GT tracks
    "predict": frozenset({"gap", "merge", "evaluate", "render", "city_fold", "city", "report"}),
    "merge": frozenset({"gap", "evaluate", "render", "city_fold", "city", "report"}),
    "evaluate": frozenset({"render", "report"}),
    "render": frozenset({"report"}),
    "gap": frozenset({"city_fold", "city", "report"}),
    "city_fold": frozenset({"city", "report"}),
    "city": frozenset({"report"}),
    "report": frozenset(),
    "train": frozenset({"gap", "predict", "merge", "evaluate", "render", "city_fold", "city", "report"}),  # a build on a checkpoint it trained
}


def forced_closure(stages: frozenset[str] | set[str] | tuple[str, ...]) -> frozenset[str]:
    """The stages `--force` recomputes: the named ones and everything downstream of them."""
    unknown = set(stages) - set(DOWNSTREAM)
    if unknown:
        raise ValueError(f"unknown stage(s) {', '.join(sorted(unknown))} (known: {', '.join(DOWNSTREAM)})")
    closure = set(stages)
    for stage in stages:
        closure |= DOWNSTREAM[stage]
    return frozenset(closure)
