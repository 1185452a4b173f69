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


def test_atomic_folder_swaps_in_one_step_and_cleans_up_after_killed_writers(tmp_path):
    import socket
    import subprocess
    import sys

    from histrackmap.fileio import atomic_folder, exchange_paths

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "1").write_text("a"), (b / "1").write_text("b")
    if not exchange_paths(a, b):
        pytest.skip("renameat2(RENAME_EXCHANGE) is not available here")
    assert (a / "1").read_text() == "b" and (b / "1").read_text() == "a"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has exited
    stale = tmp_path / f".a.{socket.gethostname()}-{pid}-abcd1234.tmp"
    alive = tmp_path / f".a.{socket.gethostname()}-{__import__('os').getpid()}-abcd1234.old"
    stale.mkdir(), alive.mkdir()
    with atomic_folder(a) as staging:
        (staging / "2").write_text("new")
    assert sorted(p.name for p in a.iterdir()) == ["2"]
    assert not stale.exists() and alive.exists()  # only the dead writer's folder goes
