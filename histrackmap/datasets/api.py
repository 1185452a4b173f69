"""The extractors' one entry point: list a split's scenes, extract one scene."""

from __future__ import annotations

from pathlib import Path

from histrackmap.datasets.base import (
    DatasetError, ExtractConfig, ExtractedScene, SceneInfo, check_dataset_and_split,
)


def _check_root(dataroot: Path) -> Path:
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise DatasetError("dataset root does not exist or is not a folder", path=dataroot)
    return dataroot


def list_scenes(dataset: str, dataroot: Path, split: str, config: ExtractConfig = ExtractConfig()) -> list[SceneInfo]:
    """Scenes of `split`, sorted by scene id. Unknown dataset or split, or a missing root: `DatasetError`."""
    check_dataset_and_split(dataset, split)
    dataroot = _check_root(dataroot)
    if dataset == "av2":
        from histrackmap.datasets import av2

        return av2.list_scenes(dataroot, split, config)
    from histrackmap.datasets import nuscenes

    return nuscenes.list_scenes(dataroot, split, config)


def extract_scene(dataset: str, dataroot: Path, scene: SceneInfo, split: str,
                  config: ExtractConfig = ExtractConfig()) -> ExtractedScene:
    """`frames` and `gt_instances` of one scene. Bad input: `DatasetError` naming file, scene, field."""
    check_dataset_and_split(dataset, split)
    dataroot = _check_root(dataroot)
    if dataset == "av2":
        from histrackmap.datasets import av2

        return av2.extract_scene(dataroot, scene, split, config)
    from histrackmap.datasets import nuscenes

    return nuscenes.extract_scene(dataroot, scene, split, config)
