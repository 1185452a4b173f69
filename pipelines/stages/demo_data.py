"""`demo_data` stage: the embedded synthetic nuScenes and AV2 datasets, as one artifact keyed by the
generator's version and code, its size config and the seed
(`histrackmap.synthetic.demo.write_demo_datasets`), and the splits it holds when not both
(`build-global-maps` on val makes the val split only: `splits_for`).

Generating it takes minutes, so the artifact is computed under the key's file lock: runs started
at once on one cache generate it once (the others wait for it, then read it)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from histrackmap.synthetic import demo
from pipelines.cache import ArtifactRef, ArtifactStore
from pipelines.codedigest import stage_code_digest
from pipelines.stages.common import DatasetRef
from pipelines.toolchain import stage_toolchain

NAME = "demo_data"
VERSION = 1
DATA_FOLDER = "data"  # the artifact holds <artifact>/data/{nuscenes,av2}/ and the generator's demo.json


@dataclass(frozen=True)
class DemoKey:
    seed: int
    generator_version: int
    config: demo.DemoConfig  # sizes: scenes, keyframes, image sizes


@dataclass(frozen=True)
class DemoSplitsKey:
    """The key of an artifact holding only some splits (the whole demo keeps `DemoKey`, and its key)."""

    seed: int
    generator_version: int
    config: demo.DemoConfig
    splits: tuple[str, ...]


def run_demo_data(store: ArtifactStore, seed: int = 0, config: demo.DemoConfig | None = None, *,
                  force: bool = False, splits: tuple[str, ...] = demo.SPLITS) -> ArtifactRef:
    """The demo datasets of `seed` (`config`: default the generator's); `splits`: only these (the main
    job on val reads no train scene; the val split is a third of the generator's work). A one-split
    artifact is its own (a store that holds both splits still makes it): the same command gives the
    same keys on any store."""
    key = _key(seed, config, splits)

    def compute(folder: Path) -> dict:
        written = demo.write_demo_datasets(folder / DATA_FOLDER, seed, config=key.config,
                                           splits=getattr(key, "splits", demo.SPLITS))
        return {"roots": {"nuscenes": _relative(written.nuscenes_root, folder), "av2": _relative(written.av2_root, folder)},
                "splits": {name: list(splits) for name, splits in written.splits.items()},
                "scenes": {name: {split: list(ids) for split, ids in by_split.items()}
                           for name, by_split in written.scenes.items()},
                "seed": seed}

    return store.run(NAME, VERSION, config=key, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__), compute=compute, force=force,
                     exclusive=True)


def splits_for(split: str) -> tuple[str, ...]:
    """The demo splits a run on `split` reads (`demo_datasets`' names): that one, else both."""
    for name in demo.SPLITS:
        if split == name or split.endswith(f"_{name}"):
            return (name,)
    return demo.SPLITS


def demo_key_exists(store: ArtifactStore, seed: int = 0, config: demo.DemoConfig | None = None) -> bool:
    """Whether `store` already holds a valid demo data artifact of `seed` (nothing is generated)."""
    return _lookup(store, seed, config, demo.SPLITS) is not None


def _lookup(store: ArtifactStore, seed: int, config: demo.DemoConfig | None, splits: tuple[str, ...]
            ) -> ArtifactRef | None:
    from pipelines.cache import action_key

    key = action_key(NAME, VERSION, _key(seed, config, splits), {}, code=stage_code_digest(__name__),
                     toolchain=stage_toolchain(__name__))
    return store.lookup(NAME, key)


def _key(seed: int, config: demo.DemoConfig | None, splits: tuple[str, ...]) -> DemoKey | DemoSplitsKey:
    whole = _demo_key(seed, config)
    chosen = tuple(split for split in demo.SPLITS if split in splits)
    if chosen == demo.SPLITS:
        return whole
    if not chosen or len(chosen) != len(set(splits)):
        raise ValueError(f"demo splits must be some of {', '.join(demo.SPLITS)}, got {tuple(splits)!r}")
    return DemoSplitsKey(whole.seed, whole.generator_version, whole.config, chosen)


def _demo_key(seed: int, config: demo.DemoConfig | None) -> DemoKey:
    return DemoKey(seed=seed, generator_version=demo.GENERATOR_VERSION,
                   config=config if config is not None else demo.DemoConfig())


def demo_datasets(ref: ArtifactRef, split: str) -> list[DatasetRef]:
    """The demo's datasets for a split name (`train` or `val`, or a dataset's own split name)."""
    datasets = []
    for name, relative in sorted(ref.meta["roots"].items()):
        splits = ref.meta["splits"].get(name, [])
        chosen = _match_split(split, splits)
        if chosen is None:
            raise ValueError(f"the demo {name} dataset has no split {split!r} (it has: {', '.join(splits)})")
        datasets.append(DatasetRef(dataset=name, root=str(Path(ref.path) / relative), split=chosen))
    return datasets


def _match_split(split: str, splits: list[str]) -> str | None:
    if split in splits:
        return split
    candidates = [s for s in splits if s.endswith(f"_{split}")]
    return candidates[0] if len(candidates) == 1 else None


def _relative(path: Path, folder: Path) -> str:
    path = Path(path).absolute()
    try:
        return path.relative_to(Path(folder).absolute()).as_posix()
    except ValueError as error:
        raise ValueError(f"write_demo_datasets wrote {path} outside its output folder {folder}") from error
