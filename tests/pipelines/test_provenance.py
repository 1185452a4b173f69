"""`pipelines.provenance`: the training data's recipe is the same wherever the same data is made the same
way (another cache, another copy of the dataset with other mtimes) and changes with how it is made."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from histrackmap.types import Roi
from pipelines.cache import ArtifactStore
from pipelines.dag import RunPlan, run_plan
from pipelines.executor import SyncExecutor
from pipelines.provenance import arithmetic_digest, data_recipe, generating_artifact
from pipelines.stages.common import DatasetRef
from pipelines.training import scene_pairs


def _recipe(root: Path, cache: Path, **changes) -> str:
    import dataclasses

    dataset = DatasetRef("nuscenes", str(root), "mini_val")
    plan = dataclasses.replace(RunPlan(datasets=(dataset,)), **changes)
    pairs = scene_pairs(run_plan(plan, ArtifactStore(cache), SyncExecutor(), progress=False))
    assert len(pairs) == 2
    return data_recipe(pairs, dataset.root_path)


def test_the_recipe_holds_across_caches_and_copies_and_follows_the_config(nuscenes_root, tmp_path, monkeypatch):
    import pipelines.cache

    monkeypatch.setattr(pipelines.cache, "CONTENT_HASH_MAX_BYTES", 0)  # every file "large": known by size and mtime
    copy = tmp_path / "copy"
    shutil.copytree(nuscenes_root, copy)
    for path in copy.rglob("*"):
        os.utime(path, ns=(1_000_000_000, 1_000_000_000))  # the same bytes, other mtimes
    first = _recipe(nuscenes_root, tmp_path / "a")
    assert _recipe(copy, tmp_path / "b") == first
    from histrackmap.datasets.base import ExtractConfig

    assert _recipe(nuscenes_root, tmp_path / "a", extract=ExtractConfig(roi=Roi(100.0, 50.0))) != first
    (copy / "v1.0-mini" / "ego_pose.json").write_text((copy / "v1.0-mini" / "ego_pose.json").read_text() + " ")
    assert _recipe(copy, tmp_path / "c") != first  # the dataset's files changed (here: a size)


def test_a_generated_dataset_is_known_by_its_artifact(tmp_path):
    store = ArtifactStore(tmp_path / "cache")

    def compute(folder: Path) -> dict:
        (folder / "data" / "nuscenes").mkdir(parents=True)
        return {}

    ref = store.run("demo_data", 1, config={"seed": 0}, compute=compute)
    assert generating_artifact(Path(ref.path) / "data" / "nuscenes") == {"stage": "demo_data", "key": ref.key}
    assert generating_artifact(tmp_path) is None
    assert len(arithmetic_digest()) == 64 and arithmetic_digest() == arithmetic_digest()
