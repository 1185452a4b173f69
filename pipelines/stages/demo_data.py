"""`demo_data` stage: the embedded synthetic nuScenes and AV2 datasets, as one artifact keyed by the
generator's code and version and the seed (`histrackmap.synthetic.demo.write_demo_datasets`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.stages.common import DatasetRef, code_digest

NAME = "demo_data"
VERSION = 1
CODE_MODULES = ("histrackmap.synthetic", "pipelines.stages.demo_data")


@dataclass(frozen=True)
class DemoConfig:
    seed: int = 0
    generator_version: str = ""  # histrackmap.synthetic.demo's own version constant, filled by run_demo_data


def run_demo_data(store: ArtifactStore, seed: int = 0, *, force: bool = False) -> ArtifactRef:
    from histrackmap.synthetic import demo

    version = str(getattr(demo, "GENERATOR_VERSION", getattr(demo, "VERSION", "")))

    def compute(folder: Path) -> dict:
        written = demo.write_demo_datasets(folder, seed)
        return {"roots": {"nuscenes": _relative(written.nuscenes_root, folder), "av2": _relative(written.av2_root, folder)},
                "splits": {name: list(splits) for name, splits in written.splits.items()}, "seed": seed}

    return store.run(NAME, VERSION, config=DemoConfig(seed=seed, generator_version=version),
                     code=code_digest(*CODE_MODULES), compute=compute, force=force)


def demo_datasets(ref: ArtifactRef, split: str) -> list[DatasetRef]:
    """The demo's datasets for a split name (`val`, `train`, or a dataset's own split name)."""
    datasets = []
    for name, relative in sorted(ref.meta["roots"].items()):
        splits = ref.meta["splits"].get(name, [])
        chosen = _match_split(split, splits)
        if chosen is None:
            raise ValueError(f"the demo {name} dataset has no split matching {split!r} (it has: {', '.join(splits)})")
        datasets.append(DatasetRef(dataset=name, root=str(Path(ref.path) / relative), split=chosen))
    return datasets


def _match_split(split: str, splits: list[str]) -> str | None:
    if split in splits:
        return split
    candidates = [s for s in splits if s.endswith(f"_{split}") or s.endswith(split)]
    return candidates[0] if len(candidates) == 1 else None


def _relative(path: Path, folder: Path) -> str:
    path = Path(path).absolute()
    try:
        return path.relative_to(Path(folder).absolute()).as_posix()
    except ValueError as error:
        raise ValueError(f"write_demo_datasets wrote {path} outside its output folder {folder}") from error
