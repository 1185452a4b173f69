import json
import os
import stat

import pytest

from histrackmap.fileio import atomic_copy, atomic_write_bytes, atomic_write_json


def test_atomic_write_leaves_no_temporary_and_normal_permissions(tmp_path):
    target = atomic_write_bytes(tmp_path / "a" / "x.bin", b"abc")
    assert target.read_bytes() == b"abc"
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.bin"]
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


def test_failed_json_write_keeps_the_old_file(tmp_path):
    target = atomic_write_json(tmp_path / "r.json", {"a": 1})
    with pytest.raises(ValueError):
        atomic_write_json(target, {"a": float("nan")})  # allow_nan=False
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_atomic_copy(tmp_path):
    source = atomic_write_bytes(tmp_path / "s", b"123")
    assert atomic_copy(source, tmp_path / "d" / "t").read_bytes() == b"123"


def test_atomic_folder_publishes_whole_or_nothing(tmp_path):
    from histrackmap.fileio import atomic_folder, folder_mode

    target = tmp_path / "artifact"
    with atomic_folder(target) as staging:
        (staging / "a.txt").write_text("1")
    assert (target / "a.txt").read_text() == "1"
    assert stat.S_IMODE(target.stat().st_mode) == folder_mode()
    with pytest.raises(RuntimeError):
        with atomic_folder(target) as staging:
            (staging / "b.txt").write_text("half")
            raise RuntimeError("killed mid-write")
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"]  # the old folder, untouched
    with atomic_folder(target) as staging:
        (staging / "c.txt").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"]  # replaced whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["artifact"]  # no staging or retired folder left
