"""The command line as a batch job meets it: progress lines in a log file, Ctrl-C, an unreachable
scheduler, and exit statuses that mean what `--help` says (2 only before the run starts)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.cli import EXIT_FAILED_SCENES, EXIT_INTERRUPTED, EXIT_OUTPUT, EXIT_USAGE, main

REPO_ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}


def _build_argv(root: Path, tmp_path: Path, *extra: str) -> list[str]:
    return ["build-global-maps", "--dataset", "nuscenes", "--dataroot", str(root), "--split", "mini_val",
            "--predictor", "simulate", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), *extra]


def test_a_log_file_gets_one_plain_line_per_finished_scene_and_no_bar(nuscenes_root, tmp_path):
    log_file = tmp_path / "log.txt"
    with open(log_file, "w") as stderr:  # `> log.txt 2>&1`: stderr is no terminal
        done = subprocess.run([sys.executable, "-m", "pipelines", *_build_argv(nuscenes_root, tmp_path),
                               "--scheduler", "sync"], env=ENV, stdout=stderr, stderr=stderr, timeout=600)
    text = log_file.read_text()
    assert done.returncode == 0, text[-3000:]
    assert "\r" not in text and "scenes:" not in text  # no tqdm bar, no bar fragments
    lines = text.splitlines()
    scene_lines = [line for line in lines if re.fullmatch(r"\d\d:\d\d:\d\d INFO  \[\d/2\] nuscenes/scene-\d{4} "
                                                          r"done in \d+\.\d s", line)]
    assert [line.split()[2] for line in scene_lines] == ["[1/2]", "[2/2]"]
    assert sorted(line.split()[3] for line in scene_lines) == ["nuscenes/scene-0103", "nuscenes/scene-0916"]
    # beside the stage lines: each scene's line comes after its last stage's
    for line in scene_lines:
        scene = line.split()[3]
        render = next(i for i, other in enumerate(lines) if f"{scene} render:" in other)
        assert lines.index(line) > render


def test_ctrl_c_exits_130_and_leaves_no_output_folder(nuscenes_root, tmp_path):
    # SIGINT as a terminal gives it: a test run started in the background by a non-interactive shell
    # (`cmd &`) inherits SIGINT ignored, and a Python started with it ignored never raises KeyboardInterrupt
    process = subprocess.Popen([sys.executable, "-m", "pipelines", *_build_argv(nuscenes_root, tmp_path),
                                "--scheduler", "sync", "--no-progress"], env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = []
    deadline = time.monotonic() + 300
    for line in process.stderr:  # interrupt once the first scene's stages run
        seen.append(line)
        if " extract: computed " in line or time.monotonic() > deadline:
            process.send_signal(signal.SIGINT)
            break
    rest = process.communicate(timeout=120)[1]
    assert process.returncode == EXIT_INTERRUPTED, "".join(seen) + rest
    assert "interrupted: the artifacts finished so far stay in the cache" in rest
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_unreachable_scheduler_is_refused_with_exit_2(nuscenes_root, tmp_path, capsys):
    assert main(_build_argv(nuscenes_root, tmp_path, "--scheduler", "tcp://127.0.0.1:1", "--no-progress")) == EXIT_USAGE
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_missing_checkpoint_is_refused_before_the_run(nuscenes_root, tmp_path, capsys):
    argv = _build_argv(nuscenes_root, tmp_path, "--scheduler", "sync", "--no-progress")
    argv[argv.index("simulate")] = "histrackmap"
    assert main([*argv, "--checkpoint", str(tmp_path / "absent.safetensors")]) == EXIT_USAGE
    assert "absent.safetensors" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()  # refused before any work


@pytest.mark.parametrize("raised, status", [
    (FileNotFoundError("<cache>/extract/ab/abcd/frames.parquet: no such Parquet file"), EXIT_OUTPUT),
    (ValueError("nuscenes/mini_val: 1 scene(s) failed to extract; refusing to train on a partial split"),
     EXIT_FAILED_SCENES),
])
def test_errors_raised_after_the_run_started_are_not_usage_errors(nuscenes_root, tmp_path, monkeypatch, capsys,
                                                                  raised, status):
    """Exit 2 is for what is refused before the run starts; a file gone from the cache mid-run is 3, a
    run that failed is 1."""
    import pipelines.dag

    def failing_run(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202 - the run, failing once started
        raise raised

    monkeypatch.setattr(pipelines.dag, "run_plan", failing_run)
    assert main(_build_argv(nuscenes_root, tmp_path, "--scheduler", "sync", "--no-progress")) == status
    assert str(raised) in capsys.readouterr().err
