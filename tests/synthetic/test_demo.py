"""The demo datasets: both formats, real split names, the same bytes for a seed, reuse, errors."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import pytest

from histrackmap.datasets import api
from histrackmap.synthetic.demo import (
    DemoConfig,
    av2_log_ids,
    av2_log_plans,
    nuscenes_scene_names,
    nuscenes_scene_order,
    write_demo_datasets,
)

TINY = DemoConfig(nuscenes_train=1, nuscenes_val=1, nuscenes_keyframes=3, av2_train=1, av2_val=1, av2_sweeps=5,
                  world_grid=(3, 2))
GROWN = dataclasses.replace(TINY, nuscenes_train_extra=2, av2_train_extra=2, av2_train_worlds=2)
TABLES = "nuscenes/v1.0-trainval/"  # the nuScenes tables list every written scene


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return write_demo_datasets(tmp_path_factory.mktemp("demo") / "data", seed=0, config=TINY, workers=1)


def test_demo_has_both_datasets_with_train_and_val(demo):
    assert demo.splits == {"nuscenes": ("train", "val"), "av2": ("train", "val")}
    for dataset, root in (("nuscenes", demo.nuscenes_root), ("av2", demo.av2_root)):
        for split in ("train", "val"):
            scenes = api.list_scenes(dataset, root, split)
            assert tuple(s.scene_id for s in scenes) == demo.scenes[dataset][split]
            assert all(s.n_frames >= 2 for s in scenes)
    # the scene names are real ones in both the official split and the newsplit
    for split in ("train", "val"):
        assert [s.scene_id for s in api.list_scenes("nuscenes", demo.nuscenes_root, f"newsplit_{split}")] == list(
            demo.scenes["nuscenes"][split])
    assert (demo.av2_root / "sensor" / "train").is_dir() and (demo.av2_root / "sensor" / "val").is_dir()


def test_same_seed_same_bytes_other_seed_other_world(demo, tmp_path):
    again = write_demo_datasets(tmp_path / "again", seed=0, config=TINY, workers=2)  # two processes: same bytes
    first, second = digests(demo.root), digests(again.root)
    assert first == second and len(first) > 100
    minimal = DemoConfig(nuscenes_train=1, nuscenes_val=0, nuscenes_keyframes=1, av2_train=1, av2_val=0, av2_sweeps=1,
                         world_grid=(3, 2))
    other = write_demo_datasets(tmp_path / "other", seed=1, config=minimal, workers=1)
    third = digests(other.root)
    maps = lambda d: {k: v for k, v in d.items() if "log_map_archive" in k or k.endswith("boston-seaport.json")}  # noqa: E731
    assert maps(third) and set(maps(third).values()).isdisjoint(maps(first).values())
    assert other.scenes["av2"]["train"] != demo.scenes["av2"]["train"]


def test_an_existing_demo_of_the_same_seed_is_reused(demo):
    before = {p: p.stat().st_mtime_ns for p in demo.root.rglob("*") if p.is_file()}
    again = write_demo_datasets(demo.root, seed=0, config=TINY)
    assert again == demo
    assert {p: p.stat().st_mtime_ns for p in demo.root.rglob("*") if p.is_file()} == before


def test_a_folder_that_is_not_a_demo_is_never_replaced(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a demo"):
        write_demo_datasets(tmp_path / "mine", seed=0, config=TINY)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_names_and_ids_are_deterministic():
    assert nuscenes_scene_names(3, 2, 2) == nuscenes_scene_names(3, 2, 2) != nuscenes_scene_names(4, 2, 2)
    ids = av2_log_ids(0, 2, 2)
    assert ids == av2_log_ids(0, 2, 2) and len(set(ids["train"] + ids["val"])) == 4
    assert all(len(i) == 36 and i.count("-") == 4 for i in ids["train"])


@pytest.mark.parametrize("kwargs, message", [
    (dict(seed=-1), "non-negative integer"),
    (dict(seed=1.5), "non-negative integer"),
    (dict(config=DemoConfig(nuscenes_val=500)), "scene names"),
])
def test_bad_input(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        write_demo_datasets(tmp_path / "bad", **kwargs)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="av2_train"):
        DemoConfig(av2_train=-1)
    with pytest.raises(ValueError, match="nuscenes_train_extra"):
        DemoConfig(nuscenes_train_extra=-1)
    with pytest.raises(ValueError, match="asked for 582"):  # 581 train names are in both split lists
        nuscenes_scene_names(0, 12, 4, 570)
    for worlds in (0, 6):
        with pytest.raises(ValueError, match="av2_train_worlds"):
            DemoConfig(av2_train_extra=8, av2_train_worlds=worlds)
    with pytest.raises(ValueError, match="need at least 2 extra train logs"):
        DemoConfig(av2_train_extra=1, av2_train_worlds=3)


def test_extra_train_names_are_drawn_after_the_first_draw():
    first = nuscenes_scene_names(0, 12, 4)
    grown = nuscenes_scene_names(0, 12, 4, 5)
    more = nuscenes_scene_names(0, 12, 4, 8)
    assert grown["val"] == more["val"] == first["val"]
    assert set(first["train"]) < set(grown["train"]) < set(more["train"])
    assert len(grown["train"]) == 17 and not set(more["train"]) & set(first["val"])
    # timestamp slots: the first draw (train and val) sorted, as before, then the extras as drawn
    order = nuscenes_scene_order(0, DemoConfig(nuscenes_train_extra=5))
    assert order[:16] == tuple(sorted(first["train"] + first["val"])) == nuscenes_scene_order(0, DemoConfig(nuscenes_train_extra=0))
    assert set(order[16:]) == set(grown["train"]) - set(first["train"])
    assert nuscenes_scene_order(0, DemoConfig(nuscenes_train_extra=8))[:21] == order


def test_extra_av2_logs_take_the_slots_after_the_val_logs_and_go_round_robin_over_the_train_worlds():
    plans = av2_log_plans(0, DemoConfig(av2_train=2, av2_val=2, av2_train_extra=3, av2_train_worlds=3))
    assert [(p.split, p.slot, p.world, p.city) for p in plans] == [
        ("train", 0, "av2-train", "PIT"), ("train", 1, "av2-train", "PIT"),
        ("val", 2, "av2-val", "WDC"), ("val", 3, "av2-val", "WDC"),
        ("train", 4, "av2-train-1", "ATX"), ("train", 5, "av2-train-2", "DTW"), ("train", 6, "av2-train", "PIT")]
    base = av2_log_plans(0, DemoConfig(av2_train=2, av2_val=2))
    assert plans[:4] == base
    ids = av2_log_ids(0, 2, 2, 3)
    assert ids["val"] == av2_log_ids(0, 2, 2)["val"] and set(av2_log_ids(0, 2, 2)["train"]) < set(ids["train"])
    assert sorted(p.log_id for p in plans if p.split == "train") == list(ids["train"])


def test_growing_the_train_split_leaves_every_val_and_first_draw_file_the_same_bytes(demo, tmp_path):
    grown = write_demo_datasets(tmp_path / "grown", seed=0, config=GROWN, workers=1)
    assert grown.scenes["nuscenes"]["val"] == demo.scenes["nuscenes"]["val"]
    assert grown.scenes["av2"]["val"] == demo.scenes["av2"]["val"]
    assert len(grown.scenes["nuscenes"]["train"]) == 3 and len(grown.scenes["av2"]["train"]) == 3
    before, after = digests(demo.root), digests(grown.root)
    kept = [k for k in before if not k.startswith(TABLES) and k != "demo.json"]
    assert any(f"sensor/val/{demo.scenes['av2']['val'][0]}/" in k for k in kept)
    assert len([k for k in kept if k.startswith("nuscenes/samples/")]) > 10
    assert {k: after.get(k) for k in kept} == {k: before[k] for k in kept}
    # the new scenes are there; the second train world is another city's map
    assert len([k for k in after if k.startswith("nuscenes/samples/")]) == 2 * len(
        [k for k in before if k.startswith("nuscenes/samples/")])
    cities = sorted(k.rsplit("____", 1)[1].split("_")[0] for k in after if "log_map_archive" in k)
    assert cities == ["ATX", "PIT", "PIT", "WDC"]
    # the val scenes extract to the same tables; the val-only demo of the grown config is the same files
    val = write_demo_datasets(tmp_path / "val", seed=0, config=GROWN, workers=1, splits=("val",))
    part = digests(val.root)
    assert not [k for k in part if any(i in k for i in grown.scenes["av2"]["train"])]
    assert {k: part[k] for k in part if not k.startswith(TABLES) and k != "demo.json"} == {
        k: before[k] for k in part if not k.startswith(TABLES) and k != "demo.json"}
    for dataset, root in (("nuscenes", demo.nuscenes_root), ("av2", demo.av2_root)):
        grown_root = grown.nuscenes_root if dataset == "nuscenes" else grown.av2_root
        for scene, again in zip(api.list_scenes(dataset, root, "val"), api.list_scenes(dataset, grown_root, "val"),
                                strict=True):
            first, second = api.extract_scene(dataset, root, scene, "val"), api.extract_scene(dataset, grown_root, again, "val")
            assert first.frames.equals(second.frames) and first.gt_instances.equals(second.gt_instances)


def test_a_val_only_demo_holds_the_val_scenes_of_the_whole_one_byte_for_byte(demo, tmp_path):
    val = write_demo_datasets(tmp_path / "val", seed=0, config=TINY, workers=1, splits=("val",))
    assert val.splits == {"nuscenes": ("val",), "av2": ("val",)}
    assert val.scenes == {d: {"val": demo.scenes[d]["val"]} for d in ("nuscenes", "av2")}
    whole, part = digests(demo.root), digests(val.root)
    # every file of a val scene or log is the same bytes; no train scene or log is written
    train_ids = demo.scenes["av2"]["train"]
    assert not [k for k in part if any(i in k for i in train_ids)] and any(demo.scenes["av2"]["val"][0] in k for k in part)
    nuscenes_files = [k for k in part if k.startswith("nuscenes/") and not k.startswith("nuscenes/v1.0-trainval/")]
    assert len(nuscenes_files) > 10 and {k: part[k] for k in nuscenes_files} == {k: whole[k] for k in nuscenes_files}
    av2_files = [k for k in part if k.startswith("av2/")]
    assert {k: part[k] for k in av2_files} == {k: whole[k] for k in av2_files}
    assert len([k for k in whole if k.startswith("nuscenes/samples/")]) == 2 * len(
        [k for k in part if k.startswith("nuscenes/samples/")])  # one train and one val scene in TINY
    assert not (val.av2_root / "sensor" / "train").exists()
    # and the extracted scene is the same tables
    for dataset, root, part_root in (("nuscenes", demo.nuscenes_root, val.nuscenes_root),
                                     ("av2", demo.av2_root, val.av2_root)):
        assert [s.scene_id for s in api.list_scenes(dataset, part_root, "val")] == list(demo.scenes[dataset]["val"])
        for scene, again in zip(api.list_scenes(dataset, root, "val"), api.list_scenes(dataset, part_root, "val")):
            first, second = api.extract_scene(dataset, root, scene, "val"), api.extract_scene(dataset, part_root, again, "val")
            assert first.frames.equals(second.frames) and first.gt_instances.equals(second.gt_instances)


def test_demo_splits_are_checked(tmp_path):
    for splits in ((), ("test",), ("val", "mini")):
        with pytest.raises(ValueError, match="demo splits"):
            write_demo_datasets(tmp_path / "bad", seed=0, config=TINY, splits=splits)
    assert not (tmp_path / "bad").exists()
