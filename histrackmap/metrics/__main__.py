"""Command line: mAP / C-mAP / G-mAP of plain Parquet files.

    python -m histrackmap.metrics all --frames F.parquet --gt GT.parquet --pred PRED.parquet \
        --global-map G.parquet --roi 60x30 --per-scene --out result.json
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_specs import frames as frames_spec
from data_specs import global_map as global_map_spec
from data_specs import gt_instances as gt_spec
from data_specs import predictions as pred_spec
from data_specs.common import ContractError
from histrackmap.fileio import atomic_write_json
from histrackmap.metrics.config import PROTOCOLS, MetricsConfig, MetricsError
from histrackmap.metrics.scene import Summary, evaluate_scene, pool
from histrackmap.types import ROI_60X30, Roi

NAMES = {"map": "mAP", "cmap": "C-mAP", "gmap": "G-mAP"}
DESCRIPTION = """\
Score vector-map predictions against ground truth, per scene and pooled over all scenes
(pooled = every scene's match records ranked together, as MapTracker pools frames).

  map   mAP, the MapTracker / StreamMapNet protocol: eval GT simplify(0.2) at 200 points,
        each prediction compared with its nearest GT only (--protocol maptr: 100 points and
        MapTR's 2 m buffer pre-filter).
  cmap  C-mAP (MapTracker): mAP matching plus the track consistency rule; needs gt_track_id
        and prediction track_id (derived as MapTracker does where they are null).
  gmap  G-mAP (HisTrackMap): the merged global map (--global-map) against the rasterised
        global GT (--gmap-segment-frames N: segments of N frames, each merged anew from the
        tracked predictions, no --global-map needed).
  all   all three (G-mAP only when it has a global map or segments).

--protocol changes mAP only; C-mAP is always MapTracker's (200 points).

Thresholds follow the ROI: 60x30 -> 0.5/1.0/1.5 m, 100x50 -> 1.0/1.5/2.0 m. The printed table
is in percent; the JSON (--out) holds fractions per class and threshold, pooled and (with
--per-scene) per scene. Bad input is an error and writes nothing."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m histrackmap.metrics", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("metric", choices=["map", "cmap", "gmap", "all"], help="which metric(s) to compute")
    parser.add_argument("--frames", type=Path, required=True, help="frames table (Parquet, data_specs.frames)")
    parser.add_argument("--gt", type=Path, required=True, help="gt_instances table (Parquet)")
    parser.add_argument("--pred", type=Path, required=True, help="predictions table (Parquet)")
    parser.add_argument("--global-map", type=Path, default=None,
                        help="global_map table (GeoParquet, the merge stage's output); needed by gmap")
    parser.add_argument("--roi", default=ROI_60X30.name, help="region of interest, x extent x y extent in metres "
                        "(default 60x30; thresholds exist for 60x30 and 100x50)")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="maptracker",
                        help="chamfer protocol of mAP (default maptracker)")
    parser.add_argument("--gmap-segment-frames", type=int, default=0, metavar="N",
                        help="G-mAP on segments of N frames instead of the whole scene (default 0: whole scene)")
    parser.add_argument("--derive-track-ids", action="store_true",
                        help="C-mAP: ignore given prediction track ids and derive them as MapTracker's tool does")
    parser.add_argument("--per-scene", action="store_true", help="also print and store each scene's numbers")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON (fractions) here")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress")
    return parser


def _by_scene(table: pa.Table) -> dict[str, pa.Table]:
    ids = table.column("scene_id")
    return {scene: table.filter(pc.equal(ids, scene)) for scene in pc.unique(ids).to_pylist()}


def _check_scene_ids(frames: dict, gt: dict, pred: dict, gmap: dict | None, paths: argparse.Namespace) -> None:
    for name, tables, path in (("gt", gt, paths.gt), ("predictions", pred, paths.pred),
                               ("global_map", gmap, paths.global_map)):
        if tables is None:
            continue
        unknown = sorted(set(tables) - set(frames))
        if unknown:
            raise MetricsError(f"{path}: {name} has scene ids not in {paths.frames}: {unknown[:5]}")
    if set(gt) != set(pred):
        only_gt, only_pred = sorted(set(gt) - set(pred)), sorted(set(pred) - set(gt))
        raise MetricsError(f"scene ids of {paths.gt} and {paths.pred} do not match: only in GT {only_gt[:5]}, "
                           f"only in predictions {only_pred[:5]}")


def _format_table(summary: Summary, config: MetricsConfig, title_suffix: str = "") -> str:
    lines = []
    for name, records in summary.metrics.items():
        info = records.summary()
        protocol = f", {config.protocol} protocol" if name == "map" else ""
        lines.append(f"{NAMES[name]} (ROI {config.roi.name}{protocol}){title_suffix}, "
                     f"{summary.n_scenes[name]} scene(s)")
        for class_name, values in info["classes"].items():
            cells = "  ".join(f"@{t}={_pct(v)}" for t, v in values["AP_at"].items())
            lines.append(f"  {class_name:<13} AP {_pct(values['AP'])}   {cells}   n_gt {values['n_gt']}  "
                         f"n_pred {values['n_pred']}")
        lines.append(f"  {'mean':<13} {NAMES[name]} {_pct(info['mean'])}")
    return "\n".join(lines)


def _pct(value: float | None) -> str:
    return "   n/a" if value is None else f"{100.0 * value:6.2f}"


def run(args: argparse.Namespace) -> dict:
    metrics: tuple[str, ...] = ("map", "cmap", "gmap") if args.metric == "all" else (args.metric,)
    segments = args.gmap_segment_frames > 0
    if args.metric == "all" and args.global_map is None and not segments:
        metrics = ("map", "cmap")
        logging.getLogger(__name__).warning("no --global-map: G-mAP skipped")
    if "gmap" in metrics and args.global_map is None and not segments:
        raise MetricsError("gmap needs --global-map (the merge stage's global_map GeoParquet) "
                           "or --gmap-segment-frames")
    config = MetricsConfig(roi=Roi.parse(args.roi), metrics=metrics, protocol=args.protocol,
                           cmap_derive_track_ids="always" if args.derive_track_ids else "auto",
                           gmap_segment_frames=args.gmap_segment_frames)
    frames = _by_scene(frames_spec.validate(args.frames))
    gt = _by_scene(gt_spec.validate(args.gt))
    pred = _by_scene(pred_spec.validate(args.pred))
    use_map = "gmap" in metrics and not segments
    gmap = _by_scene(global_map_spec.validate(args.global_map)) if use_map else None
    _check_scene_ids(frames, gt, pred, gmap, args)
    sources = {"frames": str(args.frames), "gt": str(args.gt), "pred": str(args.pred),
               "global_map": str(args.global_map)}
    empty_map = global_map_spec.empty().replace_schema_metadata(  # a scene absent from --global-map
        {**(global_map_spec.SCHEMA.metadata or {}), **global_map_spec.geo_metadata("none", ["LineString"], None)})
    results = []
    for scene_id in sorted(frames):
        results.append(evaluate_scene(
            frames[scene_id], gt.get(scene_id, gt_spec.empty()), pred.get(scene_id, pred_spec.empty()),
            None if gmap is None else gmap.get(scene_id, empty_map), config, sources))
    summary = pool(results)
    print(_format_table(summary, config))
    if args.per_scene:
        for result in results:
            print(_format_table(pool([result]), config, f" scene {result.scene_id}"))
    document = {"config": config.to_dict(), "n_frames": int(np.sum([r.n_frames for r in results])),
                **summary.to_dict(per_scene=args.per_scene)}
    if args.out is not None:
        atomic_write_json(args.out, document, indent=1)
    return document


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        run(args)
    except (MetricsError, ContractError, FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
