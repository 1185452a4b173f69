"""Training at scale on CPU (gloo): the clip sampler, DataLoader workers, data-parallel equality, resume after a kill."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from histrackmap.model.checkpoint import (load_checkpoint, load_training_state, save_checkpoint, sidecar_path,
                                          training_state_path)
from histrackmap.training.data import SceneFrameCache
from histrackmap.training.loader import ClipSampler, EpochPlan, clip_loader, step_clips
from histrackmap.model.model import HisTrackMap
from histrackmap.training.schedule import TrainConfig, build_optimizer
from histrackmap.training.train import main

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
# the key biases of attention get a zero gradient (softmax ignores a shift shared by all keys): their
# float rounding noise, normalised by Adam, moves them by up to lr per step, depending on the summation order
KEY_BIAS = ".in_proj_bias"  # nn.MultiheadAttention's [query; key; value] biases


def _env() -> dict[str, str]:
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _ranks(argv: list[str], world_size: int = 2) -> list[subprocess.Popen]:
    """`world_size` processes of `argv` in one gloo process group over loopback (what torchrun sets)."""
    port = _free_port()
    return [subprocess.Popen([sys.executable, *argv], cwd=REPO, start_new_session=True, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True,
                             env={**_env(), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world_size),
                                  "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
            for rank in range(world_size)]


def _wait(processes: list[subprocess.Popen], timeout: float = 240.0) -> None:
    for process in processes:
        output, _ = process.communicate(timeout=timeout)
        assert process.returncode == 0, output[-3000:]


def _differences(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, float]:
    """Max |a - b| per tensor, the key slice of the attention in-projection biases left out."""
    out = {}
    for name, value in a.items():
        diff = (value.double() - b[name].double()).abs()
        if name.endswith(KEY_BIAS):
            channels = len(diff) // 3
            diff[channels:2 * channels] = 0.0
        out[name] = float(diff.max()) if diff.numel() else 0.0
    return out


def _init(tmp_path: Path, config, name: str) -> Path:  # noqa: ANN001
    torch.manual_seed(0)
    path = tmp_path / name
    save_checkpoint(path, HisTrackMap(config), data_fingerprint="init")
    return path


# ---- sampling and loading --------------------------------------------------------------------------
def test_an_epoch_starts_a_clip_at_every_frame_once_however_the_batch_is_split() -> None:
    config = TrainConfig.for_stage(3, steps=13, clips_per_step=2, seed=3)
    lengths = [8, 5]  # 13 samples per epoch: 13 steps of 2 clips are 2 epochs
    one = ClipSampler(lengths, config, world_size=1)
    assert one.plan == EpochPlan(13, 2) and one.plan.steps_per_epoch == 6.5 and one.plan.steps_for(2) == 13
    assert one.plan.epoch(13) == 2.0 and one.plan.steps_for(0.1) == 1
    keys = list(one)
    assert len(keys) == 26 and [k.sample for k in keys] == list(range(26))
    every = [(0, f) for f in range(8)] + [(1, f) for f in range(5)]
    epochs = [[(k.scene_index, k.positions[0]) for k in keys[e * 13:(e + 1) * 13]] for e in (0, 1)]
    assert sorted(epochs[0]) == sorted(epochs[1]) == every and epochs[0] != epochs[1]  # reshuffled
    for key in keys:
        n, first = lengths[key.scene_index], key.positions[0]
        assert list(key.positions) == sorted(set(key.positions)) and key.positions[-1] - first < 10
        assert len(key.positions) == min(5, n - first)  # cut at the scene's end
    # two ranks of one clip each take the same global slots; a sampler resumed at step 5 continues alike
    halves = [ClipSampler(lengths, dataclasses.replace(config, clips_per_step=1), rank=r, world_size=2)
              for r in (0, 1)]
    assert [k for pair in zip(*halves) for k in pair] == keys
    assert list(ClipSampler(lengths, config, start_step=5)) == keys[10:]
    other_seed = list(ClipSampler(lengths, dataclasses.replace(config, seed=4)))
    assert [k.positions for k in other_seed] != [k.positions for k in keys]


def test_loader_workers_yield_the_batches_of_the_synchronous_path(tiny_scene, config, frame_cache) -> None:  # noqa: ANN001
    train_config = TrainConfig.for_stage(3, steps=4, clips_per_step=2)
    sampler = ClipSampler([6], train_config)
    expected = [step_clips(frame_cache, sampler, step) for step in range(4)]
    torch.manual_seed(123)
    before = torch.get_rng_state()
    loaded = list(clip_loader(SceneFrameCache(frame_cache.scenes, tiny_scene.dataroot, config,
                                              keep=False), sampler, workers=2))
    assert torch.equal(torch.get_rng_state(), before)  # the loader draws nothing from torch's generator
    assert len(loaded) == 4
    for batch, want in zip(loaded, expected):
        assert [clip.key for clip in batch] == [clip.key for clip in want]
        for clip, other in zip(batch, want):
            for frame, ref in zip(clip.frames, other.frames, strict=True):
                assert (frame.scene_id, frame.frame_index) == (ref.scene_id, ref.frame_index)
                assert np.array_equal(frame.images.rgb, ref.images.rgb)
                assert np.array_equal(frame.images.image_SE3_local, ref.images.image_SE3_local)
                assert np.array_equal(frame.local2global, ref.local2global)
                for field in ("class_ids", "points", "closed", "seg"):
                    assert torch.equal(getattr(frame.targets, field), getattr(ref.targets, field))
                assert np.array_equal(frame.targets.track_ids, ref.targets.track_ids)


def test_training_state_keeps_every_ranks_generator(tmp_path: Path, config) -> None:  # noqa: ANN001
    model = HisTrackMap(config)
    optimizer = build_optimizer(model, TrainConfig())
    states = [{"torch": torch.Generator().manual_seed(seed).get_state()} for seed in (11, 22)]
    out = tmp_path / "m.safetensors"
    save_checkpoint(out, model, data_fingerprint="x", optimizer=optimizer, trainer_state={"step": 1},
                    rng_states=states)
    for rank, seed in ((1, 22), (0, 11)):
        load_training_state(training_state_path(out), optimizer, rank=rank)
        assert torch.equal(torch.rand(3), torch.rand(3, generator=torch.Generator().manual_seed(seed)))


# ---- data parallel -------------------------------------------------------------------------------
@pytest.mark.slow
def test_two_ranks_of_two_clips_step_like_one_process_of_four(tiny_scene, config, tmp_path: Path) -> None:
    """Each rank's last clip is one frame (no tracks, no BEV memory): the prior fusion and memory
    weights get gradients only in `no_sync` backward passes, and still reach every rank, averaged."""
    init = _init(tmp_path, config, "init.safetensors")
    script = HERE / "ddp_steps.py"
    args = [str(tiny_scene.extracted), str(tiny_scene.dataroot), str(init)]
    ranks = _ranks([str(script), *args, str(tmp_path / "two.safetensors")])
    spec = importlib.util.spec_from_file_location("ddp_steps", script)
    helper = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(helper)
    helper.main(*(Path(a) for a in args), tmp_path / "one.safetensors")  # the 4 clips in this process
    _wait(ranks)
    one, two = load_file(str(tmp_path / "one.safetensors")), load_file(str(tmp_path / "two.safetensors"))
    start = load_file(str(init))
    differences = _differences(one, two)
    assert max(differences.values()) < 1e-6, sorted(differences.items(), key=lambda kv: -kv[1])[:5]
    moved = _differences(one, start)
    assert moved["prior_fusion.bev_attention.attention.in_proj_weight"] > 1e-4  # the case is exercised


@pytest.mark.slow
def test_torchrun_two_processes_match_one_process_with_twice_the_batch(tiny_scene, config, tmp_path: Path) -> None:
    """`torchrun --nproc-per-node 2` x 1 clip per step and one process x 2 clips, 6 steps (2 epochs of the
    6-frame scene): the same weights within 1e-6 (the key biases aside, see KEY_BIAS); the sidecar
    states the epochs; a 1-process --resume of the 2-process run is refused."""
    init = _init(tmp_path, config, "init.safetensors")
    common = ["--extracted", str(tiny_scene.extracted), "--dataroot", str(tiny_scene.dataroot), "--init", str(init),
              "--epochs", "2", "--threads", "1"]
    two = tmp_path / "two" / "model.safetensors"
    launch = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                               "-m", "histrackmap.training.train", *common, "--clips-per-step", "1", "--out", str(two)],
                              cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    one = tmp_path / "one" / "model.safetensors"
    assert main([*common, "--clips-per-step", "2", "--out", str(one)]) == 0
    _wait([launch])
    differences = _differences(load_file(str(one)), load_file(str(two)))
    assert max(differences.values()) < 1e-6, sorted(differences.items(), key=lambda kv: -kv[1])[:5]
    extra = json.loads(sidecar_path(two).read_text())["extra"]
    assert extra["world_size"] == 2 and extra["global_batch"] == 2 and extra["samples_per_epoch"] == 6
    assert extra["epochs"] == 2.0 and extra["steps_per_epoch"] == 3.0 and extra["train_config"]["steps"] == 6
    assert main([*common, "--clips-per-step", "1", "--out", str(two), "--resume"]) == 2  # saved by 2 processes


@pytest.mark.slow
def test_a_killed_two_process_run_resumes_to_the_uninterrupted_weights(tiny_scene, config, tmp_path: Path) -> None:
    """Dropout 0.1, so each rank's torch generator matters: killed (SIGKILL) after a checkpoint and
    resumed, the run ends with exactly the weights of the run that was never interrupted."""
    init = _init(tmp_path, dataclasses.replace(config, dropout=0.1), "init.safetensors")
    common = ["-m", "histrackmap.training.train", "--extracted", str(tiny_scene.extracted), "--dataroot",
              str(tiny_scene.dataroot), "--init", str(init), "--epochs", "3", "--clips-per-step", "1",
              "--save-every", "2", "--threads", "1"]
    whole, cut = tmp_path / "whole" / "model.safetensors", tmp_path / "cut" / "model.safetensors"
    uninterrupted = _ranks([*common, "--out", str(whole)])
    _wait(uninterrupted)
    killed = _ranks([*common, "--out", str(cut)])
    deadline = time.monotonic() + 240.0
    while not sidecar_path(cut).is_file() and time.monotonic() < deadline and killed[0].poll() is None:
        time.sleep(0.02)
    for process in killed:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
    step = json.loads(sidecar_path(cut).read_text())["step"]
    assert 2 <= step < 9, step  # killed mid-run
    _wait(_ranks([*common, "--out", str(cut), "--resume"]))
    final, reference = load_checkpoint(cut)[1], load_checkpoint(whole)[1]
    assert final.step == reference.step == 9
    a, b = load_file(str(cut)), load_file(str(whole))
    assert all(torch.equal(a[name], b[name]) for name in a)
    assert json.loads(sidecar_path(cut).read_text())["extra"]["train_config"]["seed"] == 0


def test_bf16_runs_the_forward_under_autocast_and_keeps_losses_and_weights_in_fp32(config, frame_cache) -> None:  # noqa: ANN001
    from histrackmap.training.parallel import FrameRunner
    from histrackmap.training.schedule import apply_stage
    from histrackmap.training.training import train_step

    clip = frame_cache.clip(0, [0, 1, 2])
    totals = {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        model = HisTrackMap(config)
        train_config = TrainConfig.for_stage(3, steps=1, precision=precision)
        loss_config = apply_stage(model, 3, train_config.loss)
        dtypes: list[torch.dtype] = []
        model.decoder.class_heads[0].register_forward_hook(lambda module, args, out: dtypes.append(out.dtype))
        parts = train_step(model, build_optimizer(model, train_config), [clip], loss_config, train_config,
                           np.random.default_rng(0), runner=FrameRunner(model, precision=precision))
        assert set(dtypes) == {torch.bfloat16 if precision == "bf16" else torch.float32}
        assert all(p.dtype == torch.float32 for p in model.parameters())
        totals[precision] = parts["total"]
    assert np.isfinite(totals["bf16"]) and totals["bf16"] != totals["fp32"]
    assert totals["bf16"] == pytest.approx(totals["fp32"], rel=0.05)
    assert TrainConfig(precision="bf16").identity() != TrainConfig().identity()  # --resume refuses a switch
