"""`render` stage: frames + global map + G-mAP matching -> `global_map.png` (the global map with
the rasterised global GT beneath and G-mAP's verdicts at its middle threshold, histrackmap.viz)
and `scene_view.json` (the same as compact JSON for the report page, histrackmap.viz.scene_view).

Its own stage so that a change of drawing re-runs neither the merge nor the metrics; it reads
the evaluate stage's `global_gt.parquet` and `gmap_matches.parquet` (without them, e.g. with
segmented G-mAP, the PNG shows the predictions alone).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from histrackmap.fileio import atomic_write_json
from histrackmap.viz.global_map_png import RenderStyle, render_global_map
from histrackmap.viz.overlay import GmapOverlay
from histrackmap.viz.scene_view import scene_view
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from pipelines.stages import evaluate, extract, merge
from pipelines.toolchain import stage_toolchain

NAME = "render"
VERSION = 1
PNG_FILE = "global_map.png"
VIEW_FILE = "scene_view.json"


@dataclass(frozen=True)
class RenderConfig:
    png: bool = True
    style: RenderStyle = field(default_factory=RenderStyle)


def run_render(store: ArtifactStore, extracted: ArtifactRef, merged: ArtifactRef, evaluated: ArtifactRef,
               config: RenderConfig, *, force: bool = False) -> ArtifactRef:
    def compute(folder: Path) -> dict:
        frames = extract.read_frames(extracted)
        global_map = merge.read_global_map(merged)
        tables = evaluate.read_match_tables(evaluated)
        dataset, scene_id = extracted.meta.get("dataset", ""), extracted.meta.get("scene_id", "")
        if config.png:
            overlay = GmapOverlay.from_tables(*tables) if tables is not None else None
            render_global_map(global_map, frames, folder / PNG_FILE, title=f"{dataset} {scene_id}",
                              style=config.style, overlay=overlay)
        view = scene_view(global_map, frames, *(tables or (None, None)), dataset=dataset, scene_id=scene_id)
        atomic_write_json(folder / VIEW_FILE, view, separators=(",", ":"))
        return {"scene_id": scene_id, "overlay": tables is not None}

    inputs = {"extract": extracted, "merge": merged, "evaluate": evaluated}
    return store.run(NAME, VERSION, config=config, inputs=inputs, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute,
                     force=force)


def read_view_text(ref: ArtifactRef) -> str:
    return ref.file(VIEW_FILE).read_text()
