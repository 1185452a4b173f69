"""Fault suite: real processes on loopback, each fault followed by a rerun that must give exactly
the artifacts of an undisturbed run (keys and content digests), with nothing lost on the way.

Inputs: the 2-scene nuScenes dataroot of conftest, `build-global-maps --predictor simulate`. The
reference is one undisturbed in-process (sync) run; every other run must reproduce its keys and
digests, on another cache, on a LocalCluster, on a `dask scheduler` started as a subprocess, after
`--force`, after kills, corruption and full disks. Index keys are the one exception, by design:
the index key includes the dataset root (a listing is only valid for the folder it listed), so a
copy of the dataset elsewhere gets another index key, with the same content digest.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipelines.cache import ArtifactStore
from pipelines.cli import EXIT_FAILED_SCENES, EXIT_NO_WORKERS, EXIT_OUTPUT, main
from pipelines.outputs import RUN_FILE

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
N_STAGES = 1 + 2 * 7 + 2 + 1 + 1  # index, 2 scenes x (extract, gt_tracks, predict, merge, evaluate, render, gap),
#                                   2 city_fold steps, city, report


def build_argv(root: Path, cache: Path, out: Path, *extra: str) -> list[str]:
    return ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(root), "--split", "mini_val",
            "--predictor", "simulate", "--cache", str(cache), "--out", str(out), "--no-progress", *extra]


def identities(out: Path, cache: Path) -> dict[str, tuple[str, str]]:
    """(key, content digest) of every artifact the run in `out` used, read from the cache's manifests."""
    run = json.loads((out / RUN_FILE).read_text())

    def digest(stage: str, key: str) -> str:
        return json.loads((cache / stage / key[:2] / key / "manifest.json").read_text())["digest"]

    found = {f"index {name}": (key, digest("index", key)) for name, key in run["artifacts"]["index"].items()}
    for scene in run["artifacts"]["scenes"]:
        found |= {f"{scene['scene_id']} {stage}": (key, digest(stage, key)) for stage, key in scene["keys"].items()}
    found |= {f"city {name}": (key, digest("city", key)) for name, key in run["artifacts"].get("cities", {}).items()}
    found |= {f"city {name} fold {k}": (key, digest("city_fold", key))
              for name, keys in run["artifacts"].get("city_folds", {}).items() for k, key in enumerate(keys)}
    found["report"] = (run["artifacts"]["report"], digest("report", run["artifacts"]["report"]))
    return found


def assert_nothing_lost(cache: Path, out: Path | None = None) -> None:
    """Every artifact in the cache verifies, no temporary is left; `out` matches its run.json."""
    store = ArtifactStore(cache)
    store.clean_stale_temporaries()  # what killed processes left: their pids are gone
    manifests = published(cache)
    assert manifests
    for manifest in manifests:
        stage, key = manifest.parts[-4], manifest.parts[-2]
        assert store.verify(stage, key)[1] is None, manifest
    assert not [p for p in cache.glob("*/??/.tmp-*")]
    if out is not None:
        assert_out_is_one_run(out)


def assert_out_is_one_run(out: Path) -> None:
    """The output folder holds exactly the files its run.json lists, with those digests; no staging beside it."""
    from histrackmap.fileio import sha256_file

    files = json.loads((out / RUN_FILE).read_text())["files"]
    present = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {RUN_FILE}
    assert present == set(files)
    assert all(sha256_file(out / name) == entry["sha256"] for name, entry in files.items())
    assert not list(out.parent.glob(f".{out.name}.*"))


def published_digests(out: Path) -> dict[str, str]:
    """sha256 of the published files, but the scene and city reports (their seconds columns are timings)."""
    files = json.loads((out / RUN_FILE).read_text())["files"]
    return {name: entry["sha256"] for name, entry in files.items() if name not in ("scene_report.parquet", "city_report.parquet")}


def published(cache: Path, stage: str = "*") -> list[Path]:
    """Manifests of the published artifacts (not of temporary folders, whose names start with a dot)."""
    return sorted(cache.glob(f"{stage}/??/[!.]*/manifest.json"))


def when_published(cache: Path, stage: str, action, timeout_s: float = 120.0) -> threading.Thread:  # noqa: ANN001
    """Call `action()` from a thread as soon as one more artifact of `stage` is published in `cache`."""
    already = len(published(cache, stage))

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(published(cache, stage)) <= already:
            time.sleep(0.02)
        action()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def cli_process(argv: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "pipelines", *argv], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.fixture(scope="module")
def reference(nuscenes_root, tmp_path_factory):
    """An undisturbed sync run: its cache, out folder and artifact identities."""
    base = tmp_path_factory.mktemp("reference")
    cache, out = base / "cache", base / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    return cache, out, identities(out, cache)


def test_same_inputs_same_keys_and_digests_on_any_cache_and_scheduler(reference, nuscenes_root, dask_client,
                                                                      dask_processes, tmp_path):
    ref_cache, ref_out, expected = reference
    assert len(expected) == N_STAGES
    local = tmp_path / "local"
    assert main(build_argv(nuscenes_root, local / "cache", local / "out", "--scheduler",
                           dask_client.scheduler.address)) == 0
    assert identities(local / "out", local / "cache") == expected
    # a `dask scheduler` subprocess, on a copy of the dataset in another folder
    elsewhere = Path(shutil.copytree(nuscenes_root, tmp_path / "elsewhere" / "nuscenes"))
    remote = tmp_path / "remote"
    assert main(build_argv(elsewhere, remote / "cache", remote / "out", "--scheduler", dask_processes.address)) == 0
    moved = identities(remote / "out", remote / "cache")
    assert {k: v for k, v in moved.items() if not k.startswith("index")} == \
        {k: v for k, v in expected.items() if not k.startswith("index")}
    (index_key,) = [k for k in expected if k.startswith("index")]
    assert moved[index_key][0] != expected[index_key][0] and moved[index_key][1] == expected[index_key][1]
    # --force recomputes every stage after extract and gets the same bytes again
    assert main(build_argv(nuscenes_root, ref_cache, tmp_path / "forced", "--scheduler", "sync",
                           "--force", "extract")) == 0
    assert json.loads((tmp_path / "forced" / RUN_FILE).read_text())["executed"] == N_STAGES - 1
    assert identities(tmp_path / "forced", ref_cache) == expected
    for out in (local / "out", remote / "out", tmp_path / "forced"):
        assert published_digests(out) == published_digests(ref_out)


def when_computing(cache: Path, stage: str, key: str, action, timeout_s: float = 120.0) -> threading.Thread:  # noqa: ANN001
    """Call `action(pid)` from a thread as soon as a process starts computing the artifact `key` of
    `stage` in `cache` (its temporary folder `.tmp-<key>-<host>-<pid>-<nonce>` appears)."""
    pattern = f"{stage}/{key[:2]}/.tmp-{key}-*"

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = list(cache.glob(pattern))
            if found:
                action(int(found[0].name.rsplit("-", 2)[-2]))
                return
            time.sleep(0.01)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def test_worker_killed_mid_task_loses_that_work_and_another_worker_redoes_it(reference, nuscenes_root,
                                                                             dask_processes, tmp_path):
    """The worker computing scene-0916's evaluate (the slowest task: G-mAP) is killed while it does:
    its half-written artifact stays behind as its temporary folder, and the other worker publishes
    the artifact with the same key and digest."""
    _, _, expected = reference
    cache, out = tmp_path / "cache", tmp_path / "out"
    key = expected["scene-0916 evaluate"][0]
    by_pid = {worker.pid: worker for worker in dask_processes.alive()}
    killed: list[int] = []

    def kill(pid: int) -> None:
        dask_processes.kill_worker(by_pid[pid])
        killed.append(pid)

    killer = when_computing(cache, "evaluate", key, kill)
    try:
        assert main(build_argv(nuscenes_root, cache, out, "--scheduler", dask_processes.address)) == 0
        killer.join(timeout=60)
        (victim,) = killed
        assert by_pid[victim].poll() is not None
        # the work lost: the victim's temporary folder of that artifact, never published
        lost = list(cache.glob(f"evaluate/{key[:2]}/.tmp-{key}-*-{victim}-*"))
        assert len(lost) == 1, sorted(p.name for p in cache.glob("evaluate/*/.*"))
        # ... redone by the other worker: same key and digest, another process
        manifest = json.loads((cache / "evaluate" / key[:2] / key / "manifest.json").read_text())
        assert manifest["pid"] != victim and manifest["pid"] in by_pid
        assert manifest["digest"] == expected["scene-0916 evaluate"][1]
        run = json.loads((out / RUN_FILE).read_text())
        assert run["executed"] == N_STAGES  # what the lost worker computed still counts
        assert identities(out, cache) == expected
    finally:
        dask_processes.start_workers(1)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", dask_processes.address)) == 0
    assert json.loads((out / RUN_FILE).read_text())["executed"] == 0
    assert_nothing_lost(cache, out)


def test_cli_killed_mid_run_keeps_the_old_outputs_and_resumes(reference, nuscenes_root, tmp_path):
    _, _, expected = reference
    cache, out = tmp_path / "cache", tmp_path / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync", "--simulate-seed", "1")) == 0
    before = json.loads((out / RUN_FILE).read_text())
    process = cli_process(build_argv(nuscenes_root, cache, out, "--scheduler", "sync"))
    when_published(cache, "merge", lambda: process.send_signal(signal.SIGKILL)).join(timeout=120)
    process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL
    assert json.loads((out / RUN_FILE).read_text()) == before  # the previous run, untouched
    assert_nothing_lost(cache, out)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    resumed = json.loads((out / RUN_FILE).read_text())
    # at most 2 scenes x (predict, merge, evaluate, render, gap) + 2 fold steps + city + report, less the predict
    # and merge published before the kill; never index, extract, gt_tracks (seed 1's run made them)
    assert 0 < resumed["executed"] <= 12
    assert identities(out, cache) == expected
    assert_nothing_lost(cache, out)


def test_corrupted_artifacts_are_rebuilt_byte_identical(reference, nuscenes_root, tmp_path):
    ref_cache, ref_out, expected = reference
    cache = Path(shutil.copytree(ref_cache, tmp_path / "cache"))
    run = json.loads((ref_out / RUN_FILE).read_text())
    first, second = run["artifacts"]["scenes"]
    merged = cache / "merge" / first["keys"]["merge"][:2] / first["keys"]["merge"]
    original = (merged / "global_map.parquet").read_bytes()
    damaged = bytearray(original)
    damaged[len(damaged) // 2] ^= 0xFF
    (merged / "global_map.parquet").write_bytes(bytes(damaged))
    evaluated = cache / "evaluate" / second["keys"]["evaluate"][:2] / second["keys"]["evaluate"]
    manifest = (evaluated / "manifest.json").read_text()
    (evaluated / "manifest.json").write_text(manifest[: len(manifest) // 3])
    report_key = run["artifacts"]["report"]
    (cache / "report" / report_key[:2] / report_key / "summary.json").unlink()
    out = tmp_path / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    assert json.loads((out / RUN_FILE).read_text())["executed_by_stage"] == {"evaluate": 1, "merge": 1, "report": 1}
    assert (merged / "global_map.parquet").read_bytes() == original
    assert identities(out, cache) == expected and published_digests(out) == published_digests(ref_out)
    assert_nothing_lost(cache, out)


def test_concurrent_runs_on_one_cache(reference, nuscenes_root, tmp_path):
    _, _, expected = reference
    cache = tmp_path / "cache"
    processes = [cli_process(build_argv(nuscenes_root, cache, tmp_path / f"out{i}", "--scheduler", "sync"))
                 for i in range(2)]
    for process in processes:
        _, err = process.communicate(timeout=180)
        assert process.returncode == 0, err[-3000:]
    for i in range(2):
        assert identities(tmp_path / f"out{i}", cache) == expected
        assert_out_is_one_run(tmp_path / f"out{i}")
    assert_nothing_lost(cache)


_DEMO_CHILD = """
import sys
from pipelines.cache import ArtifactStore
from pipelines.stages.demo_data import run_demo_data
from histrackmap.synthetic.demo import DemoConfig
config = DemoConfig(nuscenes_train=1, nuscenes_val=2, nuscenes_keyframes=6, nuscenes_image_size=(96, 54), av2_train=1,
                    av2_val=1, av2_sweeps=24, av2_image_scale=0.05, world_grid=(3, 3))
ref = run_demo_data(ArtifactStore(sys.argv[1]), 0, config)
print(ref.executed, ref.key)
"""


def test_concurrent_runs_generate_the_demo_data_once(tmp_path):
    pytest.importorskip("histrackmap.synthetic.demo")
    cache = tmp_path / "cache"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    first = subprocess.Popen([sys.executable, "-c", _DEMO_CHILD, str(cache)], env=env, cwd=REPO, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120  # start the second run while the first one generates
    while not list(cache.glob("demo_data/??/.tmp-*")) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert first.poll() is None, first.communicate()[1][-2000:]
    second = subprocess.Popen([sys.executable, "-c", _DEMO_CHILD, str(cache)], env=env, cwd=REPO, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    (out1, err1), (out2, err2) = first.communicate(timeout=180), second.communicate(timeout=180)
    assert first.returncode == second.returncode == 0, err1[-2000:] + err2[-2000:]
    (executed1, key1), (executed2, key2) = out1.split(), out2.split()
    assert (executed1, executed2) == ("True", "False") and key1 == key2
    assert len(published(cache, "demo_data")) == 1


CAP_SYS_ADMIN, CAP_LINUX_IMMUTABLE = 21, 9


def has_capability(bit: int) -> bool:
    """Whether this process holds the Linux capability `bit` (its effective set, /proc/self/status)."""
    status = Path("/proc/self/status").read_text()
    return bool(int(next(line.split()[1] for line in status.splitlines() if line.startswith("CapEff:")), 16) >> bit & 1)


@pytest.fixture
def small_fs(tmp_path):
    """`mount(size)`: a size-limited tmpfs.

    A full disk needs a file system that can fill: a tmpfs (or a loop-mounted image) needs
    CAP_SYS_ADMIN, as any mount does, and RLIMIT_FSIZE limits one file's size, not the space (every
    other file still writes), so nothing else makes one. CI runs as root with CAP_SYS_ADMIN: there
    a refused mount fails the test; a process without the capability (a normal user, an
    unprivileged container) skips, saying so."""
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        point = tmp_path / f"fs{len(mounted)}"
        point.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            if has_capability(CAP_SYS_ADMIN):
                pytest.fail(f"mount -t tmpfs refused although this process holds CAP_SYS_ADMIN: {done.stderr.strip()}")
            pytest.skip("a size-limited file system needs CAP_SYS_ADMIN (mount -t tmpfs), which this process lacks: "
                        f"{done.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in reversed(mounted):
        subprocess.run(["umount", "-l", str(point)], capture_output=True)


def fill(ballast: Path) -> None:
    """Write `ballast` until the file system is full.

    Unbuffered, so that closing the file has nothing left to flush (a buffered writer would raise
    ENOSPC a second time from `close`, and the test would lose track of its ballast)."""
    with open(ballast, "wb", buffering=0) as handle:
        try:
            while True:
                handle.write(b"\0" * (64 << 10))
        except OSError as error:
            assert error.errno == errno.ENOSPC


def test_disk_full_mid_run_exits_3_keeps_the_previous_outputs_then_the_rerun_completes(reference, nuscenes_root,
                                                                                        small_fs, tmp_path, capsys):
    """The cache's disk fills during the run; OUT is on another disk that has room: still exit 3 and
    the previous outputs, since a store that cannot write fails the run (not one scene: exit 1)."""
    _, _, expected = reference
    disk = small_fs("64m")
    cache, out = disk / "cache", tmp_path / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync", "--simulate-seed", "1")) == 0
    before = json.loads((out / RUN_FILE).read_text())
    ballast = disk / "ballast"
    filler = when_published(cache, "predict", lambda: fill(ballast))  # the first new prediction
    capsys.readouterr()
    rc = main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync"))
    filler.join(timeout=60)
    err = capsys.readouterr().err
    assert rc == EXIT_OUTPUT, err[-3000:]  # a full store fails the run, not a scene (that would be exit 1)
    assert json.loads((out / RUN_FILE).read_text()) == before  # the previous run's outputs, untouched
    assert_out_is_one_run(out)
    assert "could not write" in err and f"StoreWriteError: {cache}/" in err and "No space left on device" in err
    assert ballast.stat().st_size > 0
    ballast.unlink()
    assert_nothing_lost(cache, out)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    assert identities(out, cache) == expected
    assert_nothing_lost(cache, out)


_FSIZE_LIMIT_BYTES = 48 << 10  # under a rendered global map PNG (about 75 KiB), over the other files


def test_a_file_over_the_size_limit_exits_3_and_keeps_the_previous_outputs(reference, nuscenes_root, tmp_path):
    """RLIMIT_FSIZE in the CLI's process: the render stage's PNG cannot be written (EFBIG; Python
    ignores SIGXFSZ). Needs no privilege, so it runs everywhere, unlike the full tmpfs above."""
    import resource

    _, _, expected = reference
    cache, out = tmp_path / "cache", tmp_path / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync", "--simulate-seed", "1")) == 0
    before = json.loads((out / RUN_FILE).read_text())

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (_FSIZE_LIMIT_BYTES, _FSIZE_LIMIT_BYTES))

    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONDONTWRITEBYTECODE="1")
    done = subprocess.run([sys.executable, "-m", "pipelines", *build_argv(nuscenes_root, cache, out, "--scheduler",
                                                                           "sync")],
                          cwd=REPO, env=env, text=True, capture_output=True, preexec_fn=limit, timeout=900)
    assert done.returncode == EXIT_OUTPUT, done.stderr[-3000:]
    assert "could not write" in done.stderr and f"StoreWriteError: {cache}/" in done.stderr
    assert "File too large" in done.stderr
    assert json.loads((out / RUN_FILE).read_text()) == before  # the previous run's outputs, untouched
    assert_nothing_lost(cache, out)  # what was published before the failure is whole
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    assert identities(out, cache) == expected


def test_write_error_while_publishing_keeps_the_old_out(reference, nuscenes_root, tmp_path, monkeypatch, capsys):
    ref_cache, _, _ = reference
    out = tmp_path / "out"
    assert main(build_argv(nuscenes_root, ref_cache, out, "--scheduler", "sync", "--simulate-seed", "2")) == 0
    before = json.loads((out / RUN_FILE).read_text())
    import pipelines.outputs

    calls = []
    real_copy = pipelines.outputs._copy

    def failing_copy(source: Path, target: Path) -> None:
        calls.append(target)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
        real_copy(source, target)

    monkeypatch.setattr(pipelines.outputs, "_copy", failing_copy)
    assert main(build_argv(nuscenes_root, ref_cache, out, "--scheduler", "sync")) == EXIT_OUTPUT
    err = capsys.readouterr().err
    assert "could not write" in err and f"{calls[2]}: cannot write the output folder {out}" in err
    assert "No space left on device" in err
    assert json.loads((out / RUN_FILE).read_text()) == before
    assert_out_is_one_run(out)


@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[str]:
    """`folder` made unwritable by something that binds this process; yields the error it gives.

    Without write bits binds a process without CAP_DAC_OVERRIDE (a normal user). Root ignores
    them, so as root: a read-only bind mount of the folder on itself (CAP_SYS_ADMIN), else the
    immutable attribute (`chattr +i`, CAP_LINUX_IMMUTABLE). Skips only where none of the three binds."""
    tried = []
    folder.chmod(0o555)
    try:
        probe = folder / ".probe"
        probe.mkdir()
        probe.rmdir()
        tried.append("write bits (ignored: CAP_DAC_OVERRIDE)")
    except PermissionError:
        try:
            yield "Permission denied"
        finally:
            folder.chmod(0o755)
        return
    folder.chmod(0o755)
    bind = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True, text=True)
    if bind.returncode == 0:
        try:
            subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], check=True, capture_output=True)
            yield "Read-only file system"
        finally:
            subprocess.run(["umount", str(folder)], check=True, capture_output=True)
        return
    tried.append(f"a read-only bind mount ({bind.stderr.strip()})")
    immutable = subprocess.run(["chattr", "+i", str(folder)], capture_output=True, text=True)
    if immutable.returncode == 0:
        try:
            yield "Operation not permitted"
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True, capture_output=True)
        return
    tried.append(f"chattr +i ({immutable.stderr.strip()})")
    pytest.skip(f"nothing makes a folder read-only for this process: tried {'; '.join(tried)}")


@contextlib.contextmanager
def read_only_stage(cache: Path, stage: str) -> Iterator[str]:
    """No new artifact of `stage` can be published in the store at `cache`: its folder made
    unwritable (`read_only`), and each of its bucket folders too where that binds one folder only
    (write bits, the immutable attribute; a read-only bind mount covers the tree)."""
    folder = cache / stage
    with contextlib.ExitStack() as stack:
        reason = stack.enter_context(read_only(folder))
        if reason != "Read-only file system":
            for bucket in sorted(p for p in folder.iterdir() if p.is_dir()):
                stack.enter_context(read_only(bucket))
        yield reason


def published_by(cache: Path, out: Path) -> dict[str, int]:
    """Artifacts per stage that the run of `out` published (by the run id in their manifests)."""
    run_id = json.loads((out / RUN_FILE).read_text())["run_id"]
    counts: dict[str, int] = {}
    for manifest in published(cache):
        if json.loads(manifest.read_text()).get("run_id") == run_id:
            counts[manifest.parts[-4]] = counts.get(manifest.parts[-4], 0) + 1
    return counts


@pytest.mark.parametrize("stage", ["city", "report"])
def test_a_store_that_cannot_write_in_the_city_or_report_task_exits_3_and_keeps_the_previous_outputs(
        reference, nuscenes_root, tmp_path, capsys, stage):
    """The city and report tasks run under the scene stages' guard: a store write error there fails
    the run (exit 3, OUT as it was), not just that task (exit 1, OUT replaced); what was published
    before stays, so the rerun computes only that task's artifact and what reads it."""
    _, _, expected = reference
    cache, out = tmp_path / "cache", tmp_path / "out"
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync", "--simulate-seed", "1")) == 0
    before = json.loads((out / RUN_FILE).read_text())
    capsys.readouterr()
    with read_only_stage(cache, stage) as reason:
        rc = main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync"))
    err = capsys.readouterr().err
    assert rc == EXIT_OUTPUT, err[-3000:]
    assert ("(location nuscenes-" if stage == "city" else "(stage report;") in err and f"stage {stage};" in err
    assert "could not write to the store" in err and reason in err
    assert f"StoreWriteError: {cache}/{stage}" in err
    assert json.loads((out / RUN_FILE).read_text()) == before  # the previous run's outputs, untouched
    assert_out_is_one_run(out)
    assert_nothing_lost(cache, out)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    assert identities(out, cache) == expected
    assert published_by(cache, out) == ({"city": 1, "report": 1} if stage == "city" else {"report": 1})


def test_read_only_out_is_refused_before_any_work(reference, nuscenes_root, tmp_path, capsys):
    _, ref_out, expected = reference
    disk = tmp_path / "disk"
    out = disk / "out"
    shutil.copytree(ref_out, out)
    cache = tmp_path / "cache"
    with read_only(disk) as reason:
        assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == EXIT_OUTPUT
    assert f"--out {out}: cannot create a folder in {disk} ({reason})" in capsys.readouterr().err
    assert not cache.exists()  # refused before any work
    assert_out_is_one_run(out)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", "sync")) == 0
    assert identities(out, cache) == expected


def test_nan_in_the_map_fails_that_scene_and_the_fixed_rerun_matches_a_clean_run(av2_log_copy, tmp_path):
    good, bad = "11111111-0000-4000-8000-000000000001", "22222222-0000-4000-8000-000000000002"
    root = tmp_path / "av2"
    av2_log_copy(root, good)
    (map_file,) = (av2_log_copy(root, bad) / "map").glob("log_map_archive_*.json")
    clean = map_file.read_bytes()
    data = json.loads(clean)
    crossing_id = sorted(data["pedestrian_crossings"])[0]
    data["pedestrian_crossings"][crossing_id]["edge1"][0]["y"] = float("nan")
    map_file.write_text(json.dumps(data))

    def argv(cache: Path, out: Path) -> list[str]:
        return ["build-global-maps", "--dataset", "av2", "--dataroot", str(root), "--split", "val", "--predictor",
                "simulate", "--cache", str(cache), "--out", str(out), "--scheduler", "sync", "--no-progress"]

    cache, out = tmp_path / "cache", tmp_path / "out"
    assert main(argv(cache, out)) == EXIT_FAILED_SCENES
    run = json.loads((out / RUN_FILE).read_text())
    (failure,) = run["failures"]
    assert failure["scene_id"] == bad and failure["stage"] == "extract"
    assert str(map_file) in failure["message"] and f"pedestrian_crossings[{crossing_id}]" in failure["message"]
    assert "field edge1" in failure["message"] and "non-finite coordinate y = nan" in failure["message"]
    assert sorted(p.name for p in (out / "global_maps").iterdir()) == [f"{good}.parquet", f"{good}.png"]
    map_file.write_bytes(clean)
    assert main(argv(cache, out)) == 0
    fixed = json.loads((out / RUN_FILE).read_text())
    assert fixed["executed_by_stage"] == {"evaluate": 1, "extract": 1, "gt_tracks": 1, "index": 1, "merge": 1,
                                          "predict": 1, "render": 1, "gap": 1, "city_fold": 1, "city": 1,
                                          "report": 1}  # the bad log, the index, its city (now both logs: the good
    # log's fold step, first by time then id, is the first run's), report
    assert main(argv(tmp_path / "clean-cache", tmp_path / "clean-out")) == 0
    assert identities(out, cache) == identities(tmp_path / "clean-out", tmp_path / "clean-cache")
    assert_nothing_lost(cache, out)


def test_all_workers_lost_fails_after_the_timeout_and_the_rerun_resumes(reference, nuscenes_root, dask_processes,
                                                                        tmp_path, capsys):
    _, _, expected = reference
    cache, out = tmp_path / "cache", tmp_path / "out"
    killer = when_published(cache, "extract", lambda: [dask_processes.kill_worker(w) for w in dask_processes.alive()])
    started = time.monotonic()
    try:
        rc = main(build_argv(nuscenes_root, cache, out, "--scheduler", dask_processes.address, "--timeout", "2"))
        elapsed = time.monotonic() - started
        killer.join(timeout=60)
        assert rc == EXIT_NO_WORKERS and elapsed < 60
        assert f"no Dask worker has been connected to the scheduler at {dask_processes.address}" in \
            capsys.readouterr().err
        assert not out.exists()
        kept = published(cache)
        assert kept  # what was published before the workers died stays
    finally:
        dask_processes.start_workers(2)
    assert main(build_argv(nuscenes_root, cache, out, "--scheduler", dask_processes.address)) == 0
    assert json.loads((out / RUN_FILE).read_text())["executed"] == N_STAGES - len(kept)
    assert identities(out, cache) == expected
    assert_nothing_lost(cache, out)
