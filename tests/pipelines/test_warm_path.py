"""What a user feels at the start and end of a run (issue 23 items 2-4): the main job on val makes the
val demo split only; a fully cached rerun starts no
LocalCluster and imports neither torch nor distributed, yet verifies and swaps OUT; the cluster is
started by the first task that needs it; its workers exit without tearing down their interpreter
(no "Worker process still alive after 4.0 seconds, killing" at the end of a normal run)."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from histrackmap.synthetic.demo import DemoConfig
from pipelines.cli import main
from pipelines.executor import LazyExecutor, SyncExecutor, open_executor
from pipelines.stages import demo_data
from pipelines.stages.predict import checkpoint_sidecar

REPO_ROOT = Path(__file__).resolve().parents[2]
SMALL_DEMO = DemoConfig(nuscenes_train=1, nuscenes_val=1, nuscenes_keyframes=3, nuscenes_image_size=(160, 90),
                        av2_train=1, av2_val=1, av2_sweeps=8, av2_image_scale=0.05, world_grid=(3, 3))

# sent by value: the workers need not import this test module
__import__("cloudpickle").register_pickle_by_value(sys.modules[__name__])


def test_the_checkpoint_sidecar_is_the_checkpoint_modules_own_rule(tmp_path: Path) -> None:
    from histrackmap.model.checkpoint import sidecar_path

    weights = tmp_path / "nets" / "demo-nuscenes.safetensors"
    assert checkpoint_sidecar(weights) == sidecar_path(weights) == tmp_path / "nets" / "demo-nuscenes.json"
    assert checkpoint_sidecar("relative.safetensors") == Path.cwd() / "relative.json"


def test_a_lazy_executor_starts_at_the_first_task_and_once() -> None:
    opened: list[str] = []

    @contextlib.contextmanager
    def start():  # noqa: ANN202
        opened.append("open")
        yield SyncExecutor()
        opened.append("closed")

    with LazyExecutor(start, "not started") as lazy:
        assert not lazy.started and lazy.description == "not started" and opened == []
        assert lazy.call(sum, [1, 2]) == 3
        assert lazy.started and lazy.description == SyncExecutor.description and opened == ["open"]
        values = lazy.run_graph({"a": (sum, [1, 1]), "b": (max, "a", 5)}, ["b"], lambda key, value: None)
        assert values == {"b": 5} and opened == ["open"]
    assert opened == ["open", "closed"]
    with LazyExecutor(start, "never needed"):
        pass
    assert opened == ["open", "closed"]  # nothing to run: never opened


WARM_RUN = """
import json, sys
from histrackmap.synthetic.demo import DemoConfig
from pipelines.cli import main
from pipelines.stages import demo_data
real = demo_data._demo_key
demo_data._demo_key = lambda seed, config: real(seed, DemoConfig(**json.loads(sys.argv[1])) if config is None else config)
code = main(sys.argv[2:])
print(json.dumps({"exit": code, "torch": "torch" in sys.modules, "distributed": "distributed" in sys.modules}))
"""


@pytest.mark.slow
def test_a_fully_cached_rerun_starts_no_cluster_and_imports_no_torch(tmp_path: Path) -> None:
    cache, out = tmp_path / "cache", tmp_path / "out"
    args = ["build-global-maps", "--cache", str(cache), "--out", str(out), "--no-progress"]
    with pytest.MonkeyPatch.context() as patch:  # cold, in this process (the shipped networks predict)
        real = demo_data._demo_key
        patch.setattr(demo_data, "_demo_key", lambda seed, config: real(seed, SMALL_DEMO if config is None else config))
        assert main([*args, "--scheduler", "sync"]) == 0
    cold = json.loads((out / "run.json").read_text())
    demos = [json.loads(m.read_text())["meta"] for m in cache.glob("demo_data/??/[!.]*/manifest.json")]
    assert [d["splits"] for d in demos] == [{"av2": ["val"], "nuscenes": ["val"]}]  # a val run makes no train scene
    cold_files = sorted(p.name for p in out.iterdir())
    (out / "stale.txt").write_text("not from a run")  # the warm run still writes OUT afresh and swaps it in
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in SMALL_DEMO.__dict__.items()}
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    env.pop("DASK_SCHEDULER_ADDRESS", None)  # the default: a LocalCluster, were anything to run
    done = subprocess.run([sys.executable, "-c", WARM_RUN, json.dumps(config), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    status = json.loads(done.stdout.strip().splitlines()[-1])
    assert status == {"exit": 0, "torch": False, "distributed": False}, done.stderr
    assert "starting a LocalCluster" not in done.stderr and "all cached" in done.stderr
    warm = json.loads((out / "run.json").read_text())
    assert warm["run_id"] != cold["run_id"] and warm["executed"] == 0
    assert warm["scheduler"].startswith("a LocalCluster of") and "started when a task needs one" in warm["scheduler"]
    assert sorted(p.name for p in out.iterdir()) == cold_files  # stale.txt went with the old folder


class _TeardownMarker:
    """Writes its file when the interpreter tears its modules down (held in sys.modules until then)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __del__(self, write=open) -> None:  # noqa: ANN001 - `open` kept: builtins may be gone at teardown
        with write(self.path, "w") as file:
            file.write("torn down")


def _torch_task_leaving_a_teardown_marker(folder: str) -> float:
    import torch

    sys.modules["_histrackmap_teardown_marker"] = _TeardownMarker(f"{folder}/teardown-{os.getpid()}")  # type: ignore
    return float(torch.ones(8, 8).sum())


@pytest.mark.slow
def test_local_cluster_workers_exit_without_teardown_or_warning(tmp_path: Path, caplog) -> None:
    caplog.set_level(logging.WARNING)
    with open_executor("local", workers=2) as executor:
        assert not executor.started
        graph = {f"t{k}": (_torch_task_leaving_a_teardown_marker, str(tmp_path)) for k in range(2)}
        values = executor.run_graph(graph, list(graph), lambda key, value: None)
        assert executor.started and values == {"t0": 64.0, "t1": 64.0}
    assert list(tmp_path.glob("teardown-*")) == []  # the processes skipped their interpreters' teardown
    assert not [r for r in caplog.records if "still alive" in r.getMessage()]


def test_the_teardown_marker_is_written_by_a_process_that_tears_down(tmp_path: Path) -> None:
    """The check above can fail: a plain process writes the marker when it exits."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from tests.pipelines.test_warm_path import _TeardownMarker; "
            "sys.modules['_marker'] = _TeardownMarker(sys.argv[2])")
    subprocess.run([sys.executable, "-c", code, str(REPO_ROOT), str(tmp_path / "teardown-plain")], check=True,
                   timeout=120, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    assert (tmp_path / "teardown-plain").read_text() == "torn down"
