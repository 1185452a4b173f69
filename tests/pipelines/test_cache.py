"""The artifact store: keys, hits, verification, atomic publish under SIGKILL, concurrent publishers."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipelines.cache import (
    ArtifactStore, action_key, canonical_json, fingerprint_files, sha256_file,
)
from pipelines.stages.predict import FileRef

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class ToyConfig:
    value: int = 1
    label: str = "x"


class Counting:
    """A compute function that writes `text` and counts its calls."""

    def __init__(self, text: str):
        self.text = text
        self.calls = 0

    def __call__(self, folder: Path) -> dict:
        self.calls += 1
        (folder / "out.txt").write_text(self.text)
        return {"length": len(self.text)}


def test_second_call_is_a_verified_hit(tmp_path):
    store = ArtifactStore(tmp_path)
    compute = Counting("hello")
    first = store.run("toy", 1, config=ToyConfig(), compute=compute)
    second = store.run("toy", 1, config=ToyConfig(), compute=compute)
    assert compute.calls == 1
    assert (first.executed, first.event) == (True, "computed")
    assert (second.executed, second.event) == (False, "hit")
    assert second == first and second.digest == first.digest
    assert second.file("out.txt").read_text() == "hello"
    assert second.meta == {"length": 5}
    folder = Path(first.path)
    assert folder == tmp_path / "toy" / first.key[:2] / first.key
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["outputs"]["out.txt"] == {"sha256": sha256_file(folder / "out.txt"), "size": 5}
    assert manifest["config"] == {"value": 1, "label": "x"}
    assert {"stage", "key", "inputs", "libraries", "wall_s"} <= set(manifest)
    assert "pyarrow" in manifest["libraries"]
    # nothing but the artifact is left in its bucket
    assert sorted(p.name for p in folder.parent.iterdir()) == [first.key]


def test_key_depends_on_each_part_and_not_on_dict_order():
    base = action_key("s", 1, {"a": 1, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "0"}])
    assert base == action_key("s", 1, {"b": [1, 2], "a": 1}, {}, fingerprint=[{"path": "f", "sha256": "0"}])
    variants = [
        action_key("t", 1, {"a": 1, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "0"}]),
        action_key("s", 2, {"a": 1, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "0"}]),
        action_key("s", 1, {"a": 2, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "0"}]),
        action_key("s", 1, {"a": 1, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "1"}]),
        action_key("s", 1, {"a": 1, "b": [1, 2]}, {}, fingerprint=[{"path": "f", "sha256": "0"}], code="c"),
    ]
    assert len({base, *variants}) == 6
    with pytest.raises(ValueError, match="not finite"):
        canonical_json({"x": float("nan")})


def test_input_artifacts_enter_the_key_by_content_digest(tmp_path):
    store = ArtifactStore(tmp_path)
    upstream_a = store.run("up", 1, config={"run": "a"}, compute=Counting("same bytes"))
    upstream_b = store.run("up", 1, config={"run": "b"}, compute=Counting("same bytes"))
    upstream_c = store.run("up", 1, config={"run": "c"}, compute=Counting("other bytes"))
    assert upstream_a.key != upstream_b.key and upstream_a.digest == upstream_b.digest
    key = lambda ref: action_key("down", 1, {}, {"up": ref})  # noqa: E731
    assert key(upstream_a) == key(upstream_b) != key(upstream_c)


def test_file_ref_is_known_by_content(tmp_path):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    first.write_text("[1]")
    second.write_text("[1]")
    assert canonical_json(FileRef.of(first)) == canonical_json(FileRef.of(second))
    second.write_text("[2]")
    assert canonical_json(FileRef.of(first)) != canonical_json(FileRef.of(second))


def test_fingerprint_tracks_content_of_small_files_and_folder_entries(tmp_path, monkeypatch):
    root = tmp_path / "data"
    (root / "log").mkdir(parents=True)
    small, large = root / "log" / "poses.feather", root / "log" / "big.bin"
    small.write_bytes(b"abc")
    large.write_bytes(b"0" * 64)
    monkeypatch.setattr("pipelines.cache.CONTENT_HASH_MAX_BYTES", 32)
    files = ["log/poses.feather", str(large), "log"]
    before = fingerprint_files(root, files)
    assert [e["path"] for e in before] == ["log", "log/big.bin", "log/poses.feather"]  # relative, sorted
    assert before[1]["mtime_ns"] == large.stat().st_mtime_ns and "sha256" not in before[1]
    os.utime(small, ns=(1, 1))  # a touch does not change a content-hashed file
    assert fingerprint_files(root, files) == before
    small.write_bytes(b"abd")
    changed = fingerprint_files(root, files)
    assert changed[2]["sha256"] != before[2]["sha256"] and changed[:2] == before[:2]
    (root / "log" / "new").write_text("")
    assert fingerprint_files(root, files)[0]["entries"] == ["big.bin", "new", "poses.feather"]
    small.unlink()
    assert fingerprint_files(root, files)[2] == {"path": "log/poses.feather", "missing": True}


@pytest.mark.parametrize("damage", ["flip_byte", "delete_file", "truncate_manifest", "same_size_rewrite"])
def test_corrupted_artifact_is_detected_and_rebuilt(tmp_path, caplog, damage):
    store = ArtifactStore(tmp_path)
    compute = Counting("the original content")
    ref = store.run("toy", 1, config=ToyConfig(), compute=compute)
    target = ref.file("out.txt")
    if damage == "flip_byte":
        data = bytearray(target.read_bytes())
        data[3] ^= 0x01
        target.write_bytes(bytes(data))
    elif damage == "delete_file":
        target.unlink()
    elif damage == "truncate_manifest":
        manifest = Path(ref.path) / "manifest.json"
        manifest.write_text(manifest.read_text()[:40])
    else:
        target.write_text("the originel content")
    assert store.lookup("toy", ref.key) is None
    with caplog.at_level(logging.WARNING, logger="pipelines.cache"):
        rebuilt = store.run("toy", 1, config=ToyConfig(), compute=compute)
    assert compute.calls == 2
    assert rebuilt.executed and rebuilt.event.startswith("rebuilt")
    assert rebuilt.key == ref.key and rebuilt.digest == ref.digest
    assert rebuilt.file("out.txt").read_text() == "the original content"
    assert any("invalid" in r.message and "rebuilding" in r.message for r in caplog.records)
    assert store.run("toy", 1, config=ToyConfig(), compute=compute).event == "hit"


def test_force_recomputes_and_replaces_in_place(tmp_path):
    store = ArtifactStore(tmp_path)
    compute = Counting("v")
    ref = store.run("toy", 1, config=ToyConfig(), compute=compute)
    forced = store.run("toy", 1, config=ToyConfig(), compute=compute, force=True)
    assert compute.calls == 2 and forced.executed and forced.event == "forced" and forced.key == ref.key
    assert store.lookup("toy", ref.key) is not None
    assert sorted(p.name for p in Path(ref.path).parent.iterdir()) == [ref.key]


def test_failing_compute_leaves_nothing(tmp_path):
    store = ArtifactStore(tmp_path)

    def broken(folder: Path) -> dict:
        (folder / "half.txt").write_text("half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        store.run("toy", 1, config=ToyConfig(), compute=broken)
    assert [p for p in (tmp_path / "toy").rglob("*") if p.is_file()] == []


# ------------------------------------------------------------------------------------------------
# processes: SIGKILL while publishing, two publishers racing

_CHILD = textwrap.dedent("""
    import json, os, sys, time
    from pathlib import Path
    import pipelines.cache as cache

    root, mode, marker = sys.argv[1], sys.argv[2], Path(sys.argv[3])

    def slow_write(folder):
        with open(folder / "big.bin", "wb") as handle:
            handle.write(b"x" * 100_000)
            handle.flush()
            if mode == "kill_in_compute":
                marker.write_text("writing")
                time.sleep(60)
            handle.write(b"y" * 100_000)
        return {"mode": "same"}

    if mode == "kill_before_rename":  # the manifest is written, the folder not yet renamed
        original = cache._write_manifest
        def write_then_stall(path, manifest):
            original(path, manifest)
            marker.write_text("published-manifest")
            time.sleep(60)
        cache._write_manifest = write_then_stall

    if mode == "race":  # wait until both racers are inside compute, then publish together
        def racing_write(folder):
            (marker / str(os.getpid())).write_text("here")
            deadline = time.time() + 30
            while len(list(marker.iterdir())) < 2 and time.time() < deadline:
                time.sleep(0.01)
            return slow_write(folder)
        compute = racing_write
    else:
        compute = slow_write

    ref = cache.ArtifactStore(root).run("toy", 1, config={"n": 200_000}, compute=compute)
    print(json.dumps({"key": ref.key, "digest": ref.digest, "event": ref.event, "path": ref.path}))
""")


def _child(tmp_path: Path, mode: str, marker: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path / "cache"), mode, str(marker)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_for(path: Path, process: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"child exited early: {process.stderr.read()}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError("child never reached the kill point")
        time.sleep(0.02)


@pytest.mark.parametrize("mode", ["kill_in_compute", "kill_before_rename"])
def test_sigkill_while_publishing_leaves_no_partial_artifact(tmp_path, mode):
    marker = tmp_path / "marker"
    child = _child(tmp_path, mode, marker)
    _wait_for(marker, child)
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    store = ArtifactStore(tmp_path / "cache")
    key = action_key("toy", 1, {"n": 200_000}, {})
    assert not store.artifact_dir("toy", key).exists()
    assert store.lookup("toy", key) is None
    leftovers = list(store.artifact_dir("toy", key).parent.iterdir())
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".tmp-")  # the dead writer's folder, not an artifact
    assert store.clean_stale_temporaries() == 1
    # a fresh run publishes the whole artifact
    rerun = _child(tmp_path, "plain", marker)
    out, err = rerun.communicate(timeout=60)
    assert rerun.returncode == 0, err
    ref = store.lookup("toy", key)
    assert ref is not None and ref.file("big.bin").stat().st_size == 200_000
    assert json.loads(out)["digest"] == ref.digest


def test_two_processes_publishing_the_same_key_both_succeed(tmp_path):
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    racers = [_child(tmp_path, "race", barrier) for _ in range(2)]
    results = []
    for racer in racers:
        out, err = racer.communicate(timeout=60)
        assert racer.returncode == 0, err
        results.append(json.loads(out))
    assert results[0]["key"] == results[1]["key"] and results[0]["digest"] == results[1]["digest"]
    assert sorted(r["event"] for r in results) == ["computed", "race-lost"]
    store = ArtifactStore(tmp_path / "cache")
    bucket = store.artifact_dir("toy", results[0]["key"]).parent
    assert [p.name for p in bucket.iterdir()] == [results[0]["key"]]  # one artifact, no leftovers
    ref = store.lookup("toy", results[0]["key"])
    assert ref is not None and ref.file("big.bin").stat().st_size == 200_000


def test_clean_stale_temporaries_spares_live_writers(tmp_path):
    store = ArtifactStore(tmp_path)
    import socket

    bucket = tmp_path / "toy" / "ab"
    live = bucket / f".tmp-abcd-{socket.gethostname()}-{os.getpid()}-0000"
    other_host = bucket / ".tmp-abcd-some-other-host-1-0000"
    live.mkdir(parents=True)
    other_host.mkdir()
    assert store.clean_stale_temporaries() == 0
    assert live.exists() and other_host.exists()
