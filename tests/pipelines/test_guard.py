"""The one guard of every graph task (scene stages, city tasks, the report): an error becomes a
failure value, a store write error one that fails the run (exit 3), and a failed input is passed
on or handed to the task as its kind says."""

from __future__ import annotations

from pipelines.cache import ArtifactRef, ArtifactStore, StoreWriteError
from pipelines.guard import GuardedTask, Upstream
from pipelines.stages.common import StageFailure

REF = ArtifactRef(stage="x", key="k" * 64, path="/nowhere", digest="d" * 64, files=())
UPSTREAM = StageFailure(scene_id="s", stage="extract", message="ValueError: bad")


def test_a_result_comes_back_with_the_task_s_time():
    ref = GuardedTask("merge", "s", lambda a: REF)(REF)
    assert ref == REF and ref.task_s >= 0.0


def test_an_error_is_the_scene_s_failure_and_a_store_write_error_the_run_s():
    def raises(error: Exception):  # noqa: ANN202
        def run(*_):  # noqa: ANN202
            raise error
        return run

    failure = GuardedTask("merge", "scene-1", raises(ValueError("no map")))(REF)
    assert (failure.scene_id, failure.stage, failure.message, failure.store_write) == (
        "scene-1", "merge", "ValueError: no map", False)
    assert "ValueError: no map" in failure.detail  # the traceback
    for stage, label in (("city", "nuscenes-boston-seaport"), ("report", "*")):
        failure = GuardedTask(stage, label, raises(StoreWriteError("/c/report/ab: cannot write")), Upstream.AS_DATA)([])
        assert (failure.scene_id, failure.stage, failure.store_write) == (label, stage, True)


def test_a_real_read_only_store_marks_the_failure_store_write(tmp_path):
    store = ArtifactStore(tmp_path / "cache")
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "report").write_text("a file where the stage's folder goes")  # mkdir fails: ENOTDIR

    def run(*_):  # noqa: ANN202
        return store.run("report", 1, config={}, compute=lambda folder: None)

    failure = GuardedTask("report", "*", run, Upstream.AS_DATA)([])
    assert isinstance(failure, StageFailure) and failure.store_write
    assert "cannot write to the artifact store" in failure.message


def test_a_failed_input_is_passed_on_or_given_to_the_task():
    called = []
    passed = GuardedTask("merge", "s", lambda *v: called.append(v) or REF)(REF, UPSTREAM)
    assert passed is UPSTREAM and not called
    seen = GuardedTask("city", "nuscenes-x", lambda *v: called.append(v) or REF, Upstream.AS_DATA)(REF, UPSTREAM)
    assert seen == REF and called == [(REF, UPSTREAM)]
