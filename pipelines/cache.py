"""Content-addressed artifact store (docs/pipeline.md, "Content-addressed cache").

An artifact is the output of one stage run: a folder `<cache>/<stage>/<key[:2]>/<key>/` with the
stage's files and a `manifest.json`. The action `key` is the sha256 of a canonical JSON of what
the output depends on (stage name and version, config, the content digests of the input
artifacts, a fingerprint of the dataset files read, the code digest, and the toolchain: the
versions of Python and of the libraries the stage's code imports, which the stage hands over
(`pipelines.toolchain.stage_toolchain`), so that an upgrade recomputes). Publishing writes into a temporary folder
beside the final one and renames it into place in one step, so a killed process leaves the whole
artifact or nothing; two processes racing on one key both succeed and keep one artifact.
Reading an artifact verifies the sha256 of every file it lists; a mismatch is a miss.

The digest covers the output files and the stage's meta data only: the manifest's time, host,
process and run id (`created_unix`, `host`, `pid`, `wall_s`, `run_id`) sit outside it, so the same
inputs give the same keys and digests on any cache and any scheduler. `run(..., exclusive=True)`
takes a per-key file lock, so that concurrent runs compute a costly artifact (the demo data) once.
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import functools
import hashlib
import json
import logging
import math
import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path, PurePath
from typing import Any

from histrackmap.fileio import file_lock, owner_is_gone, sha256_file
from pipelines.toolchain import interpreter_toolchain

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
STORE_FORMAT = 1
_TEMP_PREFIX = ".tmp-"
_TRASH_PREFIX = ".trash-"
_LOCK_PREFIX = ".lock-"
_WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})  # full or read-only
CONTENT_HASH_MAX_BYTES = 4 << 20  # dataset files up to this size are fingerprinted by content
_LIBRARIES = ("numpy", "pyarrow", "shapely", "opencv-python-headless", "scipy", "torch", "dask", "distributed",
              "av2", "nuscenes-devkit", "histrackmap")


class ArtifactError(RuntimeError):
    """The store cannot publish or read an artifact (names the folder)."""


class StoreWriteError(ArtifactError):
    """The store's file system refused a write (full, read-only, a file over its size limit, no
    permission on the store's folders): a failure of the run, not of the scene whose stage hit it
    (`run_plan` raises it; the CLI exits 3 and keeps the previous outputs)."""


# ---------------------------------------------------------------------------------------------
# canonical JSON and keys


def to_jsonable(value: Any) -> Any:
    """Plain JSON data from configs: dataclasses -> dicts, enums -> values, paths -> strings.
    An object with a `cache_identity()` method is represented by what that returns."""
    identity = getattr(value, "cache_identity", None)
    if callable(identity):  # e.g. a file known by its digest, not its path
        return to_jsonable(identity())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted(to_jsonable(v) for v in value)
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"config value {value!r} is not finite; keys need finite numbers")
        return value
    if value is None or isinstance(value, (str, int, bool)):
        return value
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return to_jsonable(value.item())
    raise TypeError(f"cannot put a {type(value).__name__} into an action key: {value!r}")


def canonical_json(value: Any) -> str:
    return json.dumps(to_jsonable(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def fingerprint_files(root: Path, files: Iterable[str | os.PathLike]) -> list[dict[str, Any]]:
    """Identity of dataset files: path (relative to `root` when inside it), size, and the sha256 of
    the content for files up to `CONTENT_HASH_MAX_BYTES`, else the mtime (ns). Missing files are
    recorded as missing (the stage that reads them then raises its own error)."""
    root = Path(root)
    located: dict[str, Path] = {}
    for name in {str(f) for f in files}:
        path = Path(name) if Path(name).is_absolute() else root / name
        try:
            located[path.relative_to(root).as_posix()] = path
        except ValueError:
            located[str(path)] = path
    entries = []
    for shown, path in sorted(located.items()):
        try:
            stat = path.stat()
        except OSError:
            entries.append({"path": shown, "missing": True})
            continue
        if path.is_dir():  # a folder is known by its entry names (a scene added or removed)
            entries.append({"path": shown, "entries": sorted(os.listdir(path))})
            continue
        entry: dict[str, Any] = {"path": shown, "size": stat.st_size}
        if stat.st_size <= CONTENT_HASH_MAX_BYTES:
            entry["sha256"] = sha256_file(path)
        else:
            entry["mtime_ns"] = stat.st_mtime_ns
        entries.append(entry)
    return entries


@functools.lru_cache(maxsize=1)
def _library_versions() -> tuple[tuple[str, str], ...]:
    """Read once per process: importlib.metadata parses every package's METADATA (milliseconds each)."""
    versions = []
    for name in _LIBRARIES:
        try:
            versions.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            continue
    return tuple(versions)


def library_versions() -> dict[str, str]:
    return dict(_library_versions())


# ---------------------------------------------------------------------------------------------
# references passed between tasks


@dataclass(frozen=True)
class ArtifactRef:
    """A small, picklable handle on a published artifact: what Dask tasks pass to each other."""

    stage: str
    key: str
    path: str  # the artifact folder
    digest: str  # content digest: sha256 over the output files' digests and the meta
    files: tuple[str, ...]
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)
    wall_s: float = field(default=0.0, compare=False)  # compute time recorded in the manifest
    executed: bool = field(default=False, compare=False)  # this call ran the stage
    event: str = field(default="hit", compare=False)  # hit | computed | rebuilt: <why> | forced | race-lost
    task_s: float = field(default=0.0, compare=False)  # time of the task that returned it (lookup included)
    run_id: str = field(default="", compare=False)  # the run that published it (manifest; outside the digest)

    def file(self, name: str) -> Path:
        if name not in self.files:
            raise KeyError(f"artifact {self.stage}/{self.key} has no file {name!r} (files: {', '.join(self.files)})")
        return Path(self.path) / name

    def as_input(self) -> dict[str, str]:
        """What a downstream action key records of this input."""
        return {"stage": self.stage, "digest": self.digest}


def action_key(stage: str, version: int, config: Any, inputs: Mapping[str, ArtifactRef | Iterable[ArtifactRef]],
               fingerprint: Any = None, code: str | None = None, toolchain: Mapping[str, str] | None = None) -> str:
    """sha256 of the canonical JSON of everything the stage's output depends on: the stage and its
    version, config, inputs' digests, dataset fingerprint, code digest and toolchain (the versions
    of the interpreter and the libraries its code imports, which the stage hands over:
    `pipelines.toolchain.stage_toolchain`; None: the interpreter only)."""
    recorded_inputs: dict[str, Any] = {}
    for name, ref in inputs.items():
        recorded_inputs[name] = ref.as_input() if isinstance(ref, ArtifactRef) else [r.as_input() for r in ref]
    payload = {"store": STORE_FORMAT, "stage": stage, "version": version, "config": config,
               "inputs": recorded_inputs, "fingerprint": fingerprint, "code": code,
               "toolchain": interpreter_toolchain() if toolchain is None else dict(toolchain)}
    return sha256_text(canonical_json(payload))


def content_digest(outputs: Mapping[str, Mapping[str, Any]], meta: Mapping[str, Any]) -> str:
    return sha256_text(canonical_json({"outputs": {n: o["sha256"] for n, o in outputs.items()}, "meta": meta}))


# ---------------------------------------------------------------------------------------------
# the store


Compute = Callable[[Path], Mapping[str, Any] | None]
"""Writes the stage's files into the given (temporary) folder; returns small JSON meta data."""


@dataclass(frozen=True)
class ArtifactStore:
    """The store at `root`. `run_id` names the run publishing through it (recorded in each manifest
    it writes, outside the digest): a run counts what it computed by it, even when a lost worker's
    result was recomputed elsewhere and came back as a hit."""

    root: Path
    run_id: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).expanduser().absolute())

    def artifact_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:2] / key

    # -- reading --------------------------------------------------------------------------------

    def verify(self, stage: str, key: str) -> tuple[dict[str, Any] | None, str | None]:
        """(manifest, None) if the artifact is complete and intact, else (None, why not)."""
        folder = self.artifact_dir(stage, key)
        manifest_path = folder / MANIFEST
        if not folder.is_dir():
            return None, "absent"
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as error:
            return None, f"{manifest_path}: unreadable manifest ({error})"
        if manifest.get("key") != key or manifest.get("stage") != stage:
            return None, f"{manifest_path}: manifest is for {manifest.get('stage')}/{manifest.get('key')}"
        for name, expected in manifest.get("outputs", {}).items():
            path = folder / name
            try:
                size = path.stat().st_size
            except OSError:
                return None, f"{path}: missing"
            if size != expected["size"]:
                return None, f"{path}: size {size}, manifest says {expected['size']}"
            if sha256_file(path) != expected["sha256"]:
                return None, f"{path}: sha256 does not match the manifest"
        return manifest, None

    def lookup(self, stage: str, key: str) -> ArtifactRef | None:
        manifest, _ = self.verify(stage, key)
        return None if manifest is None else self._ref(manifest, executed=False, event="hit")

    def _ref(self, manifest: Mapping[str, Any], *, executed: bool, event: str) -> ArtifactRef:
        return ArtifactRef(stage=manifest["stage"], key=manifest["key"],
                           path=str(self.artifact_dir(manifest["stage"], manifest["key"])),
                           digest=manifest["digest"], files=tuple(sorted(manifest["outputs"])),
                           meta=dict(manifest.get("meta", {})), wall_s=float(manifest.get("wall_s", 0.0)),
                           executed=executed, event=event, run_id=str(manifest.get("run_id", "")))

    # -- computing ------------------------------------------------------------------------------

    def run(self, stage: str, version: int, *, config: Any, compute: Compute,
            inputs: Mapping[str, ArtifactRef | Iterable[ArtifactRef]] | None = None, fingerprint: Any = None,
            code: str | None = None, toolchain: Mapping[str, str] | None = None, force: bool = False,
            exclusive: bool = False) -> ArtifactRef:
        """The artifact of (stage, version, config, inputs, fingerprint, code, toolchain): from the store
        when a valid one exists (and not `force`), else computed, published and returned. `exclusive`:
        hold the key's lock meanwhile, so that a concurrent run waits for ours instead of computing
        the same artifact (for costly stages; the race-safe publish makes it optional)."""
        inputs = dict(inputs or {})
        tools = interpreter_toolchain() if toolchain is None else dict(toolchain)
        key = action_key(stage, version, config, inputs, fingerprint, code, tools)
        if exclusive:
            with self._key_lock(stage, key):
                return self._run(stage, version, key, config=config, compute=compute, inputs=inputs,
                                 fingerprint=fingerprint, code=code, toolchain=tools, force=force)
        return self._run(stage, version, key, config=config, compute=compute, inputs=inputs, fingerprint=fingerprint,
                         code=code, toolchain=tools, force=force)

    def _run(self, stage: str, version: int, key: str, *, config: Any, compute: Compute,
             inputs: Mapping[str, ArtifactRef | Iterable[ArtifactRef]], fingerprint: Any, code: str | None,
             toolchain: Mapping[str, str], force: bool) -> ArtifactRef:
        event = "forced" if force else "computed"
        if not force:
            manifest, problem = self.verify(stage, key)
            if manifest is not None:
                return self._ref(manifest, executed=False, event="hit")
            if problem != "absent":
                log.warning("artifact %s/%s is invalid (%s): rebuilding", stage, key[:12], problem)
                event = f"rebuilt: {problem}"
        final = self.artifact_dir(stage, key)
        temp = final.parent / f"{_TEMP_PREFIX}{key}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            temp.mkdir()
        except OSError as error:
            raise StoreWriteError(f"{temp.parent}: cannot write to the artifact store ({error.strerror or error})") \
                from error
        try:
            started = time.perf_counter()
            meta = dict(compute(temp) or {})
            wall_s = time.perf_counter() - started
            outputs = _describe_outputs(temp)
            manifest = {
                "store": STORE_FORMAT, "stage": stage, "version": version, "key": key,
                "config": to_jsonable(config), "toolchain": dict(toolchain),
                "inputs": {n: (r.as_input() | {"key": r.key}) if isinstance(r, ArtifactRef)
                           else [x.as_input() | {"key": x.key} for x in r] for n, r in inputs.items()},
                "fingerprint": to_jsonable(fingerprint), "code": code,
                "outputs": outputs, "meta": to_jsonable(meta), "digest": content_digest(outputs, to_jsonable(meta)),
                "libraries": library_versions(), "wall_s": wall_s, "run_id": self.run_id,
                "created_unix": time.time(), "host": socket.gethostname(), "pid": os.getpid(),
            }
            _write_manifest(temp / MANIFEST, manifest)
            published = self._publish(temp, final, stage, key, replace=force)
        except OSError as error:
            shutil.rmtree(temp, ignore_errors=True)
            if error.errno in _WRITE_ERRNOS:  # say where: the message of a full disk names no file
                raise StoreWriteError(f"{final.parent}: cannot write the {stage} artifact {key[:12]} "
                                    f"({error.strerror or error})") from error
            raise
        except BaseException:
            shutil.rmtree(temp, ignore_errors=True)
            raise
        if published is not None:  # another process published this key first
            return self._ref(published, executed=True, event="race-lost")
        log.debug("published %s/%s in %.3f s", stage, key[:12], wall_s)
        return self._ref(manifest, executed=True, event=event)

    def _publish(self, temp: Path, final: Path, stage: str, key: str, *, replace: bool) -> dict[str, Any] | None:
        """Rename `temp` to `final`. Returns None when ours is in place, or the winner's manifest
        when a valid artifact got there first (ours is then discarded)."""
        for _ in range(5):
            if replace and final.exists():
                self._discard(final)
            try:
                os.rename(temp, final)
                _fsync_dir(final.parent)
                return None
            except OSError as error:
                if error.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.EISDIR):
                    raise StoreWriteError(f"{final}: cannot publish artifact ({error})") from error
            winner, problem = self.verify(stage, key)
            if winner is not None and not replace:
                shutil.rmtree(temp, ignore_errors=True)
                return winner
            if winner is None:
                log.warning("artifact %s/%s in place is invalid (%s): replacing it", stage, key[:12], problem)
            replace = True
        raise ArtifactError(f"{final}: could not publish after repeated concurrent replacements")

    def _key_lock(self, stage: str, key: str) -> AbstractContextManager[None]:
        """The key's lock file `<stage>/<key[:2]>/.lock-<key>` (`fileio.file_lock`)."""
        path = self.artifact_dir(stage, key).parent / f"{_LOCK_PREFIX}{key}"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
        except OSError as error:
            raise StoreWriteError(f"{path}: cannot create the lock file ({error.strerror or error})") from error
        return file_lock(path, on_wait=lambda: log.info("%s/%s: another process is computing it; waiting",
                                                          stage, key[:12]))

    def _discard(self, folder: Path) -> None:
        """Move a folder out of the way in one step, then delete it."""
        trash = folder.parent / f"{_TRASH_PREFIX}{folder.name}-{uuid.uuid4().hex[:8]}"
        try:
            os.rename(folder, trash)
        except FileNotFoundError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    def clean_stale_temporaries(self) -> int:
        """Delete temporary / trash folders left by killed processes of this host. Returns the count."""
        if not self.root.is_dir():
            return 0
        host = socket.gethostname()
        removed = 0
        for stage_dir in self.root.iterdir():
            if not stage_dir.is_dir():
                continue
            for bucket in stage_dir.iterdir():
                if not bucket.is_dir():
                    continue
                for entry in bucket.iterdir():
                    if entry.name.startswith(_TRASH_PREFIX) or (
                            entry.name.startswith(_TEMP_PREFIX) and _temp_owner_is_gone(entry.name, host)):
                        shutil.rmtree(entry, ignore_errors=True)
                        removed += 1
        if removed:
            log.info("removed %d stale temporary folder(s) under %s", removed, self.root)
        return removed


def _temp_owner_is_gone(name: str, host: str) -> bool:
    """`.tmp-<key>-<host>-<pid>-<rand>`: True when the writer was on this host and has exited."""
    parts = name[len(_TEMP_PREFIX):].split("-")
    if len(parts) < 4:
        return True
    owner_host, pid = "-".join(parts[1:-2]), parts[-2]
    return owner_host == host and pid.isdigit() and owner_is_gone(int(pid))


def _describe_outputs(folder: Path) -> dict[str, dict[str, Any]]:
    outputs = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.name != MANIFEST:
            outputs[path.relative_to(folder).as_posix()] = {"sha256": sha256_file(path), "size": path.stat().st_size}
    return outputs


def _write_manifest(path: Path, manifest: Mapping[str, Any]) -> None:
    with open(path, "w") as handle:
        json.dump(manifest, handle, indent=1, sort_keys=True, allow_nan=False)
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
