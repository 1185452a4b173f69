"""Progress of a run: one log line per finished (scene, stage) with its timing, and the finished
scenes: a tqdm bar where stderr is a terminal, else (a batch job's log, CI, `> log.txt 2>&1`) one
plain log line per finished scene, `[3/6] nuscenes/scene-0558 done in 10.8 s` (the seconds its
stages' tasks took). Fed by the executor as results arrive (`as_completed` under distributed)."""

from __future__ import annotations

import logging
import sys
from typing import Any

from pipelines.cache import ArtifactRef
from pipelines.outcome import as_outcome
from pipelines.stages.common import SceneRecord

log = logging.getLogger("pipelines.progress")


class Progress:
    def __init__(self, labels: dict[str, tuple[SceneRecord, str]], stages: tuple[str, ...], *, n_scenes: int,
                 enabled: bool = True, bar: bool | None = None):
        """`bar`: a tqdm bar (default: where stderr is a terminal), else a line per finished scene."""
        self.labels = labels
        self.remaining = {}
        for scene, _ in labels.values():
            self.remaining[(scene.dataset, scene.scene_id)] = len(stages)
        self.n_scenes = n_scenes
        self.enabled = enabled
        self.use_bar = _is_terminal(sys.stderr) if bar is None else bar
        self.bar: Any = None
        self.failed_scenes = 0
        self.finished_scenes = 0
        self.seconds: dict[tuple[str, str], float] = {}
        self.first_failure: dict[tuple[str, str], str] = {}

    def __enter__(self) -> "Progress":
        if self.enabled and self.n_scenes and self.use_bar:
            from tqdm import tqdm

            self.bar = tqdm(total=self.n_scenes, unit="scene", desc="scenes", file=sys.stderr, dynamic_ncols=True)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def on_done(self, key: str, value: Any) -> None:
        label = self.labels.get(key)
        scene, stage = label if label is not None else (None, key.split("|")[0])
        outcome = as_outcome(value, scene, stage)
        where = f"{scene.dataset}/{scene.scene_id} {stage}" if scene is not None else _place(key, stage)
        if isinstance(outcome, ArtifactRef):
            level = logging.WARNING if outcome.event.startswith("rebuilt") else logging.INFO
            log.log(level, "%s: %s%s", where, describe_ref(outcome), describe_folds(outcome))
        elif outcome.stage == stage:
            log.error("%s: FAILED: %s", where, outcome.message)
            log.debug("%s traceback:\n%s", where, outcome.detail)
        else:
            log.info("%s: skipped (%s failed)", where, outcome.stage)
        if scene is None:
            return
        scene_key = (scene.dataset, scene.scene_id)
        self.remaining[scene_key] -= 1
        if isinstance(outcome, ArtifactRef):
            self.seconds[scene_key] = self.seconds.get(scene_key, 0.0) + outcome.task_s
        elif scene_key not in self.first_failure:
            self.first_failure[scene_key] = outcome.stage
        if self.remaining[scene_key] == 0:
            self.finished_scenes += 1
            failed = self.first_failure.get(scene_key)
            if failed is not None:
                self.failed_scenes += 1
            if self.bar is not None:
                self.bar.update(1)
                if self.failed_scenes:
                    self.bar.set_postfix(failed=self.failed_scenes)
            elif self.enabled:
                verdict = "done" if failed is None else f"failed ({failed})"
                log.info("[%d/%d] %s/%s %s in %.1f s", self.finished_scenes, self.n_scenes, scene.dataset,
                         scene.scene_id, verdict, self.seconds.get(scene_key, 0.0))

def _place(key: str, stage: str) -> str:
    """A task without a scene: `city nuscenes/boston-seaport` for a city task's key, else its stage."""
    parts = key.split("|")
    return f"{stage} {parts[1]}/{parts[2]}" if stage == "city" and len(parts) >= 3 else stage


def describe_folds(ref: ArtifactRef) -> str:
    """`; fold steps: 1 computed, 150 cached` for a city task's value (pipelines.stages.city.CityRef), else ''."""
    counts = getattr(ref, "fold_counts", None)
    if counts is None:
        return ""
    folds = counts()
    return f"; fold steps: {folds['computed']} computed, {folds['cached']} cached"


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


def describe_ref(ref: ArtifactRef) -> str:
    if not ref.executed:
        return f"cached {ref.key[:12]} (verified in {ref.task_s:.2f} s)"
    what = {"computed": "computed", "forced": "recomputed (--force)", "race-lost": "computed (another run published first)"}
    text = what.get(ref.event, ref.event)
    return f"{text} {ref.key[:12]} in {ref.wall_s:.2f} s"
