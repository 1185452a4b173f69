"""Where training data came from, in terms every x86-64 machine reproduces, and which arithmetic made its bytes.

The bytes of extracted training data (hence `files_fingerprint`, the sidecar's
`training_data_fingerprint`) are reproducible on one machine only: the BLAS kernels no longer
enter (`histrackmap.geometry.exact`), but numpy's float64 sin / cos / arctan2 / exp take other code
paths on CPUs without AVX-512, glibc's libm picks FMA or SSE2 variants of the same functions (which
GEOS's buffers call too), and OpenCV dispatches per CPU; the last bits then differ, and a vertex
lying on the ROI edge can fall in or out, so GT instances can gain or lose a vertex (measured in
README "Which bits are reproducible where").

Two records, written by the `train` stage into the sidecar's `made_by`:

- `data_recipe`: sha256 of how each training scene was made: its id, the extract and gt_tracks
  stages' version, config and code digest, and the source of its dataset: the key of the store
  artifact that generated it (the demo data: its seed, generator version, sizes and code) or the
  dataset files it read (path, size, content sha256 where the store hashes content; never an
  mtime). Every machine computes the same recipe for the same data made the same way.
- `arithmetic`: sha256 of a fixed battery of the floating-point results those libraries give here.
  Two machines that agree on it give the same data bytes; a check of the bytes is meaningful only
  between them.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from pipelines.cache import MANIFEST, ArtifactRef, canonical_json, sha256_text

ScenePair = tuple[ArtifactRef, ArtifactRef]  # (extract, gt_tracks) of one scene


def data_recipe(pairs: Sequence[ScenePair], dataset_root: Path) -> str:
    """The recipe digest of the training scenes `pairs` of the dataset under `dataset_root`."""
    source = generating_artifact(dataset_root)
    scenes = []
    for extract_ref, gt_ref in sorted(pairs, key=lambda pair: str(pair[0].meta.get("scene_id"))):
        extract_manifest, gt_manifest = _manifest(extract_ref), _manifest(gt_ref)
        scene: dict[str, Any] = {"scene_id": extract_ref.meta.get("scene_id"),
                                 "extract": _how(extract_manifest), "gt_tracks": _how(gt_manifest)}
        if source is None:
            scene["files"] = [{k: v for k, v in entry.items() if k != "mtime_ns"}
                              for entry in extract_manifest.get("fingerprint") or []]
        scenes.append(scene)
    return sha256_text(canonical_json({"source": source, "scenes": scenes}))


def generating_artifact(root: Path) -> dict[str, str] | None:
    """`{stage, key}` of the store artifact whose folder holds `root` (a generated dataset), else None."""
    for folder in (Path(root).absolute(), *Path(root).absolute().parents):
        manifest = folder / MANIFEST
        if manifest.is_file():
            document = json.loads(manifest.read_text())
            if isinstance(document, dict) and {"store", "stage", "key"} <= document.keys():
                return {"stage": str(document["stage"]), "key": str(document["key"])}
    return None


def _manifest(ref: ArtifactRef) -> dict[str, Any]:
    return json.loads((Path(ref.path) / MANIFEST).read_text())


def _how(manifest: dict[str, Any]) -> dict[str, Any]:
    return {"stage": manifest["stage"], "version": manifest["version"], "config": manifest["config"],
            "code": manifest["code"]}


@lru_cache(maxsize=1)
def arithmetic_digest() -> str:
    """sha256 of numpy's, libm's, GEOS's and OpenCV's results on fixed inputs (the functions the demo
    generator and the extractors call): equal on machines whose arithmetic gives the same data bytes."""
    import cv2
    import numpy as np
    import shapely

    digest = hashlib.sha256()
    x = np.linspace(-40.0, 40.0, 200_003)
    y = np.linspace(-3.0, 5.0, 200_003)[::-1]
    for values in (np.sin(x), np.cos(x), np.tan(x / 30.0), np.arctan2(y, x), np.arcsin(y / 5.0), np.exp(y),
                   np.hypot(x, y), np.angle(np.exp(1j * x))):
        digest.update(np.ascontiguousarray(values).tobytes())
    scalars = x[::7].tolist()
    digest.update(np.array([(math.sin(v), math.cos(v), math.atan2(v, 3.0), math.tan(v / 30.0)) for v in scalars])
                  .tobytes())
    digest.update(shapely.get_coordinates(shapely.buffer(shapely.linestrings(np.c_[x[::997], y[::997]]), 0.7))
                  .tobytes())
    image = (np.add.outer(np.arange(96.0), np.arange(128.0)) % 251).astype(np.uint8)
    image = cv2.resize(np.dstack([image, image[::-1], image[:, ::-1]]), (71, 53), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    digest.update(jpeg.tobytes() if ok else b"")
    return digest.hexdigest()


__all__ = ["arithmetic_digest", "data_recipe", "generating_artifact"]
