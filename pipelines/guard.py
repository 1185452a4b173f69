"""The one guard every graph task runs under (scene stages, each location's city task, the report).

`GuardedTask` runs its stage and turns an error into a `StageFailure` value (with the traceback),
so one bad scene or location never stops the others; a `StoreWriteError` (the store is full or
read-only) is marked `store_write`, which fails the run once the graph is done (`run_plan`, the
CLI's exit 3, the previous output folder kept), whichever task hit it. What a failed input means
is the task's own: a scene's later stage passes its scene's first failure on unchanged
(`Upstream.PASS_ON`); the city task leaves a failed scene out, and the report writes its row
(`Upstream.AS_DATA`: the task gets the failures as values).
"""

from __future__ import annotations

import dataclasses
import enum
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipelines.cache import ArtifactRef, StoreWriteError
from pipelines.stages.common import StageFailure, describe_error


class Upstream(enum.Enum):
    PASS_ON = "pass on"  # a failed input is the task's result
    AS_DATA = "as data"  # the task's run gets failed inputs as values


@dataclass(frozen=True)
class GuardedTask:
    """A graph task: `run` on the inputs' values, an error returned as a `StageFailure` of `stage`
    for `label` (the scene id; `<dataset>-<location>` for a city; `*` for the report)."""

    stage: str
    label: str
    run: Callable[..., ArtifactRef]
    upstream: Upstream = Upstream.PASS_ON

    def __call__(self, *inputs: Any) -> ArtifactRef | StageFailure:
        if self.upstream is Upstream.PASS_ON:
            for value in inputs:
                if isinstance(value, StageFailure):
                    return value
        started = time.perf_counter()
        try:
            ref = self.run(*inputs)
        except Exception as error:  # reported in the run's result, never fatal to the other tasks
            return failure_of(self.stage, self.label, error)
        return dataclasses.replace(ref, task_s=time.perf_counter() - started)


def failure_of(stage: str, label: str, error: Exception) -> StageFailure:
    """The failure record of `error`, raised by `stage`'s task for `label` (call it in the except block)."""
    return StageFailure(scene_id=label, stage=stage, message=describe_error(error), detail=traceback.format_exc(),
                        store_write=isinstance(error, StoreWriteError))
