"""The `--out` guard: OUT must be absent, empty or an earlier run's output folder (it holds a
run.json), because a run replaces it whole; anything else is refused with exit 2 before any work
(no cache is made) and left exactly as it was."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipelines.cli import EXIT_USAGE, main
from pipelines.outputs import RUN_FILE


def build_argv(root: Path, cache: Path, out: Path) -> list[str]:
    return ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(root), "--split", "mini_val",
            "--predictor", "simulate", "--cache", str(cache), "--out", str(out), "--scheduler", "sync", "--no-progress"]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("out-guard") / "cache"  # the accepted runs share it: one computes


def user_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "photos"
    (folder / "2024").mkdir(parents=True)
    (folder / "2024" / "beach.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (folder / "notes.txt").write_text("keep me\n")
    return folder


def test_a_folder_of_other_things_is_refused_before_any_work(nuscenes_root, tmp_path, capsys):
    out = user_folder(tmp_path)
    before = snapshot(out)
    cache = tmp_path / "cache"
    assert main(build_argv(nuscenes_root, cache, out)) == EXIT_USAGE
    err = capsys.readouterr().err
    assert f"--out {out}: a folder with other content and no {RUN_FILE}" in err
    assert snapshot(out) == before and not cache.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]  # no staging folder beside it either


def test_a_symlink_to_a_folder_of_other_things_is_refused(nuscenes_root, tmp_path, capsys):
    target = user_folder(tmp_path)
    before = snapshot(target)
    link = tmp_path / "link"
    link.symlink_to(target, target_is_directory=True)
    assert main(build_argv(nuscenes_root, tmp_path / "cache", link)) == EXIT_USAGE
    assert "a folder with other content" in capsys.readouterr().err
    assert link.is_symlink() and snapshot(target) == before and not (tmp_path / "cache").exists()


@pytest.mark.parametrize("command", ["build-global-maps", "extract"])
def test_a_file_is_refused_before_any_work(nuscenes_root, tmp_path, capsys, command):
    out = tmp_path / "report.parquet"
    out.write_bytes(b"a user's file")
    cache = tmp_path / "cache"
    argv = build_argv(nuscenes_root, cache, out)
    if command == "extract":
        argv = ["extract", "--dataset", "nuscenes", "--dataroot", str(nuscenes_root), "--split", "mini_val",
                "--cache", str(cache), "--out", str(out), "--scheduler", "sync", "--no-progress"]
    assert main(argv) == EXIT_USAGE
    assert f"--out {out}: exists and is not a folder" in capsys.readouterr().err
    assert out.read_bytes() == b"a user's file" and not cache.exists()


def test_absent_empty_and_an_earlier_runs_folder_are_accepted(nuscenes_root, shared_cache, tmp_path):
    absent = tmp_path / "new" / "deeper" / "out"
    assert main(build_argv(nuscenes_root, shared_cache, absent)) == 0
    assert (absent / RUN_FILE).is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(build_argv(nuscenes_root, shared_cache, empty)) == 0
    assert snapshot(empty).keys() == snapshot(absent).keys()
    # an earlier run's folder is replaced whole: what a user added to it goes with the old run
    (empty / "added-later.txt").write_text("replaced with the folder\n")
    first_id = json.loads((empty / RUN_FILE).read_text())["run_id"]
    assert main(build_argv(nuscenes_root, shared_cache, empty)) == 0
    run = json.loads((empty / RUN_FILE).read_text())
    assert run["run_id"] != first_id and run["executed"] == 0
    assert not (empty / "added-later.txt").exists()
    assert set(snapshot(empty)) == set(run["files"]) | {RUN_FILE}
