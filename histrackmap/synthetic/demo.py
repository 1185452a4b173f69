"""The embedded demo data: synthetic worlds written as a nuScenes and an AV2 dataset.

`write_demo_datasets(root, seed)` writes `<root>/nuscenes` (a v1.0-trainval dataroot: train and
val scenes in one boston-seaport world) and `<root>/av2` (`sensor/train` logs in one world and
`sensor/val` logs in another, so the splits are geographically disjoint), with rendered camera
images. The same seed gives the same bytes; a root already holding the demo of the same seed and
generator version is reused as it is. Work is spread over up to two processes.

The train split grows without touching a val scene: the `*_train_extra` scenes and logs are drawn
after the first draw (`nuscenes_train` names, `av2_train` logs) and take the timestamp slots after
every first-draw and val scene, so a val scene's files are the same bytes whatever the extras; the
extra AV2 logs may drive through more train worlds (`av2_train_worlds`, other cities; never the val
world).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from histrackmap.fileio import atomic_folder
from histrackmap.synthetic.av2_writer import Av2LogSpec, write_av2_log
from histrackmap.synthetic.config import DriveConfig, WorldConfig
from histrackmap.synthetic.paint import paint_map_from_world
from histrackmap.synthetic.render import RenderStyle
from histrackmap.synthetic.rig import Av2Rig
from histrackmap.synthetic.route import plan_drive
from histrackmap.synthetic.world import World, generate_world

logger = logging.getLogger(__name__)

GENERATOR_VERSION = 1
MANIFEST = "demo.json"
NUSCENES_LOCATION = "boston-seaport"
_SKIPPED = frozenset({"scene-0499", "scene-0502", "scene-0515", "scene-0517"})
SPLITS = ("train", "val")
AV2_TRAIN_CITY = "PIT"
AV2_VAL_CITY = "WDC"
AV2_EXTRA_TRAIN_CITIES = ("ATX", "DTW", "MIA", "PAO")  # the other AV2 cities: one per extra train world


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of a demo. `DemoConfig()` is the first draw alone (no extra train scenes: what small test
    configs grow from); the demo itself is `DEMO_CONFIG`."""

    nuscenes_train: int = 12  # the first draw of train names (a val scene's timestamps depend on it)
    nuscenes_val: int = 4
    nuscenes_train_extra: int = 0  # more train names, drawn after the first draw (val bytes do not depend on it)
    nuscenes_keyframes: int = 40  # 20 s at 2 Hz
    nuscenes_image_size: tuple[int, int] = (480, 270)
    av2_train: int = 2  # the first train logs, in world "av2-train" (a val log's timestamps depend on it)
    av2_val: int = 2
    av2_train_extra: int = 0  # more train logs (val bytes do not depend on them)
    av2_train_worlds: int = 1  # train worlds the extra logs drive through, round-robin from the second
    av2_sweeps: int = 150  # 15 s at 10 Hz
    av2_image_scale: float = 0.2  # ring cameras 410x310
    world_grid: tuple[int, int] = (4, 3)

    def __post_init__(self) -> None:
        for name in ("nuscenes_train", "nuscenes_val", "nuscenes_train_extra", "av2_train", "av2_val",
                     "av2_train_extra"):
            if getattr(self, name) < 0:
                raise ValueError(f"DemoConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 1 <= self.av2_train_worlds <= 1 + len(AV2_EXTRA_TRAIN_CITIES):
            raise ValueError(f"DemoConfig.av2_train_worlds must be in [1, {1 + len(AV2_EXTRA_TRAIN_CITIES)}] "
                             f"(one city each), got {self.av2_train_worlds}")
        if self.av2_train_extra < self.av2_train_worlds - 1:
            raise ValueError(f"DemoConfig: {self.av2_train_worlds} AV2 train worlds need at least "
                             f"{self.av2_train_worlds - 1} extra train logs (one per extra world), got {self.av2_train_extra}")
        if self.nuscenes_keyframes < 1 or self.av2_sweeps < 1:
            raise ValueError("DemoConfig: scenes need at least one keyframe / sweep")


# The demo (the demo_data stage's default; `make train-demo` trains on its train split). Train: nuScenes
# 12 + 36 scenes (1,920 keyframes), AV2 2 + 22 logs over 5 worlds (912 frames); val: 4 nuScenes scenes,
# 2 AV2 logs (issue 25, benchmarks/train_data.py at a short schedule: the AV2 network's val mAP went
# 0.076 -> 0.278 -> 0.323 with 2 -> 12 -> 24 train logs).
DEMO_CONFIG = DemoConfig(nuscenes_train_extra=36, av2_train_extra=22, av2_train_worlds=5)


@dataclass(frozen=True)
class DemoDatasets:
    root: Path
    nuscenes_root: Path
    av2_root: Path
    splits: dict[str, tuple[str, ...]]  # dataset -> split names that hold demo scenes
    scenes: dict[str, dict[str, tuple[str, ...]]] = field(default_factory=dict)  # dataset -> split -> scene ids


def _seed(*parts: object) -> int:
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:8], "little")


def nuscenes_scene_names(seed: int, n_train: int, n_val: int, n_train_extra: int = 0) -> dict[str, tuple[str, ...]]:
    """Real scene names that both the official split and the newsplit put in train / val (sorted):
    `n_train` and `n_val` drawn as always, then `n_train_extra` more train names (`nuscenes_scene_order`)."""
    first, extra = _nuscenes_draw(seed, n_train, n_val, n_train_extra)
    return {"train": tuple(sorted(first["train"] + extra)), "val": first["val"]}


def nuscenes_scene_order(seed: int, config: DemoConfig) -> tuple[str, ...]:
    """Every demo scene name in its timestamp slot order: the first draw of train and val names
    sorted together, then the extra train names in the order they were drawn (so a first-draw or
    val scene keeps its slot, and its bytes, whatever the extras)."""
    first, extra = _nuscenes_draw(seed, config.nuscenes_train, config.nuscenes_val, config.nuscenes_train_extra)
    return tuple(sorted(first["train"] + first["val"])) + extra


def _nuscenes_draw(seed: int, n_train: int, n_val: int, n_train_extra: int
                   ) -> tuple[dict[str, tuple[str, ...]], tuple[str, ...]]:
    from nuscenes.utils.splits import train, val

    from data_specs.splits import nuscenes_newsplit

    newsplit = nuscenes_newsplit()
    pools = {"train": sorted(set(train) & set(newsplit["train"]) - _SKIPPED),
             "val": sorted(set(val) & set(newsplit["val"]) - _SKIPPED)}
    first = {}
    for split, count in (("train", n_train), ("val", n_val)):
        asked = count + (n_train_extra if split == "train" else 0)
        if asked > len(pools[split]):
            raise ValueError(f"only {len(pools[split])} nuScenes {split} scene names are in both split lists, asked for {asked}")
        rng = np.random.default_rng(_seed(seed, "nuscenes-names", split))
        first[split] = tuple(sorted(pools[split][i] for i in rng.choice(len(pools[split]), count, replace=False)))
    rest = [name for name in pools["train"] if name not in set(first["train"])]
    order = np.random.default_rng(_seed(seed, "nuscenes-names", "train-extra")).permutation(len(rest))
    return first, tuple(rest[i] for i in order[:n_train_extra])


def av2_log_ids(seed: int, n_train: int, n_val: int, n_train_extra: int = 0) -> dict[str, tuple[str, ...]]:
    """The log ids of each split (sorted): train logs 0 .. n_train + n_train_extra - 1."""
    return {split: tuple(sorted(_av2_log_id(seed, split, i) for i in range(count)))
            for split, count in (("train", n_train + n_train_extra), ("val", n_val))}


def _av2_log_id(seed: int, split: str, i: int) -> str:
    namespace = uuid.UUID("3b8f6a52-0c1d-4e7a-9f20-5d6c7b8a9e01")
    return str(uuid.uuid5(namespace, f"histrackmap-demo/{seed}/{split}/{i}"))


@dataclass(frozen=True)
class Av2LogPlan:
    """Where one demo log drives and when: `slot` sets its start time (an hour apart)."""

    split: str
    log_id: str
    slot: int
    world: str  # demo_world's name
    city: str
    city_key: str  # seeds the city map id


def av2_log_plans(seed: int, config: DemoConfig) -> tuple[Av2LogPlan, ...]:
    """Every demo log: the first train logs sorted (world "av2-train", PIT), the val logs sorted
    (world "av2-val", WDC), then the extra train logs in id order, round-robin over the train worlds
    from the second one ("av2-train-<k>", one other city each). Slots count on in that order, so a
    val log's slot is `av2_train` + its place whatever the extras."""
    plans = [Av2LogPlan("train", log_id, slot, "av2-train", AV2_TRAIN_CITY, "train")
             for slot, log_id in enumerate(sorted(_av2_log_id(seed, "train", i) for i in range(config.av2_train)))]
    plans += [Av2LogPlan("val", log_id, config.av2_train + j, "av2-val", AV2_VAL_CITY, "val")
              for j, log_id in enumerate(sorted(_av2_log_id(seed, "val", i) for i in range(config.av2_val)))]
    for k in range(config.av2_train_extra):
        world = (k + 1) % config.av2_train_worlds
        plans.append(Av2LogPlan("train", _av2_log_id(seed, "train", config.av2_train + k), len(plans), *(
            ("av2-train", AV2_TRAIN_CITY, "train") if world == 0
            else (f"av2-train-{world}", AV2_EXTRA_TRAIN_CITIES[world - 1], f"train-{world}"))))
    return tuple(plans)


@lru_cache(maxsize=4)
def demo_world(seed: int, which: str, grid: tuple[int, int] = (4, 3)) -> World:
    """The world of one part of the demo ('nuscenes', 'av2-train', 'av2-val', 'av2-train-<k>'): one
    WorldConfig, its own seed."""
    interior = max(grid[0] - 2, 0) * max(grid[1] - 2, 0)
    return generate_world(WorldConfig(seed=_seed(seed, "world", which) % 2**31, grid_shape=grid,
                                      n_roundabouts=min(1, interior)))


def write_nuscenes_demo(target: Path, seed: int, config: DemoConfig, scene_names: tuple[str, ...] | None = None,
                        *, workers: int = 1, only: frozenset[str] | None = None) -> Path:
    """The demo's nuScenes dataroot (one boston-seaport world, one seeded drive per scene) at
    `target`; `scene_names` default to the demo's (train and val names of both split lists).
    `only`: write just these of them (a split); each keeps the timestamps it has among all of them
    (`nuscenes_scene_order`; given names: their sorted order), so a scene's files are the same bytes
    either way. `workers` > 1 renders the camera images in
    that many processes."""
    from histrackmap.synthetic.nuscenes_writer import (
        CameraRig,
        NuScenesDatasetSpec,
        write_nuscenes_dataroot,
    )
    from histrackmap.synthetic.world_to_nuscenes import (
        image_source,
        map_geometry,
        scene_spec,
    )

    world = demo_world(seed, "nuscenes", config.world_grid)
    order = nuscenes_scene_order(seed, config) if scene_names is None else tuple(sorted(scene_names))
    scenes, styles = [], {}
    duration = (config.nuscenes_keyframes - 1) * 0.5 + 0.05
    for index, name in enumerate(order):
        if only is not None and name not in only:
            continue
        drive = plan_drive(world, DriveConfig(duration_s=duration), np.random.default_rng(_seed(seed, "drive", name)))
        start_us = 1_533_150_000_000_000 + index * 1_800_000_000 + _seed(seed, "start", name) % 1_000_000
        scenes.append(scene_spec(name, drive, start_us, config.nuscenes_keyframes, description="synthetic demo drive"))
        styles[name] = RenderStyle.from_seed(_seed(seed, "style", name) % 2**31)
    rig = CameraRig.nuscenes_default(*config.nuscenes_image_size)
    spec = NuScenesDatasetSpec(location=NUSCENES_LOCATION, map_geometry=map_geometry(world), scenes=tuple(scenes),
                               rig=rig, version="v1.0-trainval")
    return write_nuscenes_dataroot(Path(target), spec, image_source=image_source(paint_map_from_world(world), rig, styles),
                                   overwrite=True, workers=workers)


def _nuscenes_job(target: str, seed: int, config: DemoConfig, workers: int = 1,
                  only: frozenset[str] | None = None) -> str:
    write_nuscenes_demo(Path(target), seed, config, workers=workers, only=only)
    return target


def _av2_job(root: str, seed: int, config: DemoConfig, plan: Av2LogPlan) -> str:
    world = demo_world(seed, plan.world, config.world_grid)
    spec = Av2LogSpec(log_id=plan.log_id, split=plan.split, city=plan.city,
                      city_map_id=10000 + _seed(seed, "city", plan.city_key) % 90000, n_sweeps=config.av2_sweeps,
                      start_timestamp_ns=315_967_000_000_000_000 + plan.slot * 3_600_000_000_000
                      + (_seed(seed, "t0", plan.log_id) % 10**6) * 1000)
    drive = plan_drive(world, DriveConfig(duration_s=spec.duration_s), np.random.default_rng(_seed(seed, "drive", plan.log_id)))
    style = RenderStyle.from_seed(_seed(seed, "style", plan.log_id) % 2**31)
    return str(write_av2_log(Path(root), world, drive, spec, rig=Av2Rig(config.av2_image_scale), style=style,
                             paint=paint_map_from_world(world), overwrite=True))


def _run(job: tuple) -> str:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        kind, *args = job
        return _nuscenes_job(*args) if kind == "nuscenes" else _av2_job(*args)
    finally:
        cv2.setNumThreads(threads)


def _manifest(seed: int, config: DemoConfig, scenes: dict) -> dict:
    manifest = {"generator_version": GENERATOR_VERSION, "seed": seed, "config": asdict(config), "scenes": scenes}
    return json.loads(json.dumps(manifest))  # as read back from disk (tuples become lists)


def write_demo_datasets(root: Path, seed: int = 0, *, config: DemoConfig = DEMO_CONFIG, workers: int | None = None,
                        overwrite: bool = False, splits: tuple[str, ...] = SPLITS) -> DemoDatasets:
    """Write (or reuse) the demo datasets under `root`; see the module docstring.

    `splits`: which of train / val to write (default both): the main job on val reads no train
    scene. A scene's files are the same bytes whichever splits are written with it and however many
    extra train scenes there are (its timestamps come from its slot: `nuscenes_scene_order`,
    `av2_log_plans`); the nuScenes tables list only the written ones.
    `root` must not exist, be empty, or hold an earlier demo (its `demo.json`), which is replaced
    unless it is the same seed, config, splits and generator version (then it is reused as it is).
    """
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"demo seed must be a non-negative integer, got {seed!r}")
    if not splits or any(split not in SPLITS for split in splits):
        raise ValueError(f"demo splits must be some of {', '.join(SPLITS)}, got {tuple(splits)!r}")
    splits = tuple(split for split in SPLITS if split in splits)
    seed = int(seed)
    root = Path(root)
    names = nuscenes_scene_names(seed, config.nuscenes_train, config.nuscenes_val, config.nuscenes_train_extra)
    logs = av2_log_ids(seed, config.av2_train, config.av2_val, config.av2_train_extra)
    scenes = {"nuscenes": {k: list(v) for k, v in names.items() if k in splits},
              "av2": {k: list(v) for k, v in logs.items() if k in splits}}
    manifest = _manifest(seed, config, scenes)
    result = DemoDatasets(root, root / "nuscenes", root / "av2", splits={"nuscenes": splits, "av2": splits},
                          scenes={d: {k: tuple(v) for k, v in s.items()} for d, s in scenes.items()})
    manifest_path = root / MANIFEST
    if not overwrite and manifest_path.is_file():
        try:
            if json.loads(manifest_path.read_text()) == manifest:
                logger.info("demo datasets of seed %d already in %s", seed, root)
                return result
        except json.JSONDecodeError:
            pass
    if root.exists() and not (manifest_path.is_file() or (root.is_dir() and not any(root.iterdir()))):
        raise FileExistsError(f"{root} exists and is not a demo dataset folder (no {MANIFEST}); not replacing it")
    started = time.perf_counter()
    with atomic_folder(root) as staging:
        if workers is None:
            workers = 1 if multiprocessing.current_process().daemon else min(2, os.cpu_count() or 1)
        # nuScenes first, here, its images on `workers` processes (no pool inside a pool: a fork
        # from a pool's worker can deadlock), then the AV2 logs on the pool
        only = None if len(splits) == len(SPLITS) else frozenset(n for split in splits for n in names[split])
        _run(("nuscenes", str(staging / "nuscenes"), seed, config, workers, only))
        jobs = [("av2", str(staging / "av2"), seed, config, plan) for plan in av2_log_plans(seed, config)
                if plan.split in splits]
        if workers > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork")) as pool:
                list(pool.map(_run, jobs))
        else:
            for job in jobs:
                _run(job)
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    logger.info("demo datasets of seed %d written to %s in %.1f s", seed, root, time.perf_counter() - started)
    return result
