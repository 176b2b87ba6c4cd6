"""Run directories: the manifest, one JSON line per episode, resume, sharding and shard merging.

A base module (evaluation writes through it, reporting reads it, the verifier audit log uses its durable
writes :func:`append_line` and :func:`write_file_atomic`); it imports no other eve_gym package.

A run directory (``--out``) holds, in the order they are written:

* ``manifest.json``: written first, atomically (temp file + rename), by
  :meth:`RunDirectory.write_manifest`; see :func:`build_manifest` for its fields.
* ``episodes.jsonl``: one :class:`EpisodeRecord` per line, appended, flushed and ``fsync``-ed as
  each episode finishes, so a crash loses at most the episode being written. A truncated last
  line (a crash mid-write) is skipped with a warning when read, and cut off before the next append.
* ``episodes.jsonl.gz`` (instead of, or besides, ``episodes.jsonl``): the same lines gzip-compressed
  (header mtime 0, so the same records give the same bytes), written whole and atomically by
  ``eve-eval merge --compress`` and ``scripts/publish_run.sh`` (the committed folders under
  ``docs/results/``); ``eve-eval`` itself only appends to the plain file. Every reader goes through
  :func:`read_records` / :meth:`RunDirectory.read_records`, which read the compressed records first,
  then the plain ones (a compressed folder resumed with ``--resume`` appends to a new plain file).
* ``summary.json``: the aggregates of :func:`eve_gym.reporting.report.summarize`, written atomically.
* ``.lock``: the writer's lock (:class:`RunLock`, ``fcntl.flock``) and its pid; one process writes a
  folder at a time, and the kernel drops the lock of a process that dies, so a killed run's lock is
  taken over by the next one (logged).

A full filesystem (``ENOSPC``, ``EDQUOT``) while a line is appended cuts the file back to its last
whole line and raises :class:`DiskFull` (one line, naming the file); ``--resume`` after space is
freed reruns the episode that was not recorded.

Episode record fields (one JSON object per line; every arm uses the same schema):

* ``arm`` (str): the arm's name, e.g. ``"base"`` (unsteered) or ``"eve"`` (steered).
* ``task`` (str): the environment id, e.g. ``"PickCube-v1"``.
* ``episode_id`` (int): the episode index ``i`` within the run; seed ``seed + i`` (STYLE §11).
* ``seed`` (int): the seed the episode was reset with; equal across arms for a paired comparison.
* ``success_once`` (bool): the task succeeded on at least one step (ManiSkill's name). This is the
  success the report counts.
* ``success_at_end`` (bool): the task was in success on the last step.
* ``length`` (int): env steps taken.
* ``return`` (float): sum of rewards.
* ``subtask`` (str): the failure classifier's subtask (``pick``, ``place``, ``open``, ``close``).
* ``failure_label`` (str): the episode's label from :mod:`eve_gym.ops.failure_modes`.
* ``events`` (list[str]): the event sequence the label was computed from.
* ``triggers`` (int): replans on which STAC flagged the candidates.
* ``interventions`` (int): replans where the executed chunk was changed from the base policy's.
* ``verifier_calls`` (int): verifier requests made (each ensemble member counts).
* ``abstentions`` (int): verifier replies that abstained (no choice).
* ``fallbacks`` (int): triggered replans that ended with no reference, so the base policy's chunk
  was executed.
* ``diverged`` (int): interventions whose guided sample diverged.
* ``stac_max`` (float): the largest per-replan MMD score of the episode; NaN when none was scored.
* ``stac_cum`` (float): the final cumulative STAC score.
* ``latency`` (dict[str, float]): seconds summed over the episode, keys ``sample_s``, ``stac_s``,
  ``verify_s``, ``incorporate_s``, ``env_s`` and ``total_s``.
* ``wall_s`` (float): wall-clock seconds of the episode, as measured by the runner.
* ``error`` (str | null): the exception text when the episode crashed, else null. A crashed
  episode keeps its record but is not counted in k/n (nothing was measured); the report counts it
  under ``errors``.
* ``faults`` (dict[str, int], optional): counted faults of the episode that did not end it:
  verifier abstentions by kind (``timeout``, ``connection``, ``http_5xx``, ``empty``,
  ``malformed``, ``oversized``, ``invalid_choice``, ...; see
  :func:`eve_gym.verifiers.client.fault_kind`) and non-finite policy chunks replaced by a safe
  one (``nonfinite_candidates``, ``nonfinite_guided``).
* ``extra`` (dict, optional): anything else (e.g. video path); not interpreted here.

The identity of a record is ``(arm, task, episode_id)`` (:func:`record_key`); resume skips the
keys already present and merging de-duplicates on them.

Every file is strict JSON: a NaN or infinite float (e.g. ``stac_max`` of an episode that never
replanned) is written as ``null``; :meth:`RunDirectory.read_records` turns a ``null`` float field
back into ``float("nan")``.

Example:
    >>> import tempfile
    >>> run = RunDirectory(tempfile.mkdtemp())
    >>> _ = run.write_manifest({"seeds": [0, 1]})
    >>> run.append(make_record(arm="base", task="PickCube-v1", episode_id=0, seed=0))
    >>> run.done_keys()
    {('base', 'PickCube-v1', 0)}
    >>> shard_episodes(5, 1, 2)
    [1, 3]
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import gzip
import json
import logging
import os
import platform
import shlex
import socket
import subprocess
import tempfile
import zlib
from collections.abc import Iterable, Sequence
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from eve_gym.numerics import numerics_report
from eve_gym.version import __version__ as eve_gym_version

__all__ = [
    "COST_FIELDS",
    "EPISODES_GZ_NAME",
    "EPISODES_NAME",
    "LATENCY_FIELDS",
    "LOCK_NAME",
    "MANIFEST_NAME",
    "RECORD_FIELDS",
    "SUMMARY_NAME",
    "DiskFull",
    "EpisodeRecord",
    "LatencyRecord",
    "RunDirectory",
    "RunLock",
    "RunLocked",
    "append_line",
    "is_disk_full",
    "write_file_atomic",
    "build_manifest",
    "compress_records",
    "episodes_files",
    "gzip_bytes",
    "has_records",
    "make_record",
    "merge_runs",
    "read_records",
    "read_text",
    "record_key",
    "shard_episodes",
    "validate_record",
    "without_timings",
]

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
EPISODES_NAME = "episodes.jsonl"
EPISODES_GZ_NAME = EPISODES_NAME + ".gz"
SUMMARY_NAME = "summary.json"
LOCK_NAME = ".lock"

LATENCY_FIELDS: tuple[str, ...] = ("sample_s", "stac_s", "verify_s", "incorporate_s", "env_s", "total_s")
"""Keys of ``EpisodeRecord["latency"]``: seconds per stage, summed over the episode."""

_LIBRARIES: tuple[str, ...] = ("torch", "numpy", "gymnasium", "mani_skill", "sapien", "diffusers")

# Fields ignored when deciding whether two records of the same key disagree: timings never repeat.
_TIMING_FIELDS: frozenset[str] = frozenset({"latency", "wall_s"})


class LatencyRecord(TypedDict):
    """Seconds spent per stage, summed over one episode."""

    sample_s: float
    stac_s: float
    verify_s: float
    incorporate_s: float
    env_s: float
    total_s: float


# NOTE: functional syntax because `return` is a keyword; `extra` is optional (subclass below).
_EpisodeRecordBase = TypedDict(
    "_EpisodeRecordBase",
    {
        "arm": str,
        "task": str,
        "episode_id": int,
        "seed": int,
        "success_once": bool,
        "success_at_end": bool,
        "length": int,
        "return": float,
        "subtask": str,
        "failure_label": str,
        "events": list[str],
        "triggers": int,
        "interventions": int,
        "verifier_calls": int,
        "abstentions": int,
        "fallbacks": int,
        "diverged": int,
        "stac_max": float,
        "stac_cum": float,
        "latency": LatencyRecord,
        "wall_s": float,
        "error": "str | None",
    },
)


class EpisodeRecord(_EpisodeRecordBase, total=False):
    """One line of ``episodes.jsonl``; the fields are documented in the module docstring."""

    faults: dict[str, int]
    extra: dict[str, Any]


RECORD_FIELDS: tuple[str, ...] = tuple(_EpisodeRecordBase.__annotations__)
"""The required fields of an :class:`EpisodeRecord`, in schema order."""

COST_FIELDS: tuple[str, ...] = ("triggers", "interventions", "verifier_calls", "abstentions", "fallbacks", "diverged")
"""Per-episode cost counters of an :class:`EpisodeRecord` (their means per episode are a summary's ``cost``)."""

_INT_FIELDS = ("episode_id", "seed", "length", *COST_FIELDS)
_FLOAT_FIELDS = ("return", "stac_max", "stac_cum", "wall_s")
_BOOL_FIELDS = ("success_once", "success_at_end")
_STR_FIELDS = ("arm", "task", "subtask", "failure_label")


def record_key(record: EpisodeRecord | dict[str, Any]) -> tuple[str, str, int]:
    """The identity key ``(arm, task, episode_id)`` of a record.

    Example:
        >>> record_key({"arm": "eve", "task": "PickCube-v1", "episode_id": 3})
        ('eve', 'PickCube-v1', 3)
    """
    return str(record["arm"]), str(record["task"]), int(record["episode_id"])


def make_record(*, arm: str, task: str, episode_id: int, seed: int, **fields: Any) -> EpisodeRecord:
    """An :class:`EpisodeRecord` with neutral defaults for every field not given.

    Defaults: a failure (``success_once = success_at_end = False``), zero counts and latencies,
    NaN STAC scores, ``failure_label = "unknown"``, no error. Meant for runners that fill the
    record field by field, and for tests.

    Raises:
        ValueError: on an unknown field name or a field of the wrong type (:func:`validate_record`).

    Example:
        >>> r = make_record(arm="base", task="PickCube-v1", episode_id=0, seed=7, success_once=True)
        >>> r["success_once"], r["latency"]["total_s"], r["error"]
        (True, 0.0, None)
    """
    latency = {name: 0.0 for name in LATENCY_FIELDS}
    latency.update(fields.pop("latency", {}))
    record: dict[str, Any] = {
        "arm": arm,
        "task": task,
        "episode_id": episode_id,
        "seed": seed,
        "success_once": False,
        "success_at_end": False,
        "length": 0,
        "return": 0.0,
        "subtask": "",
        "failure_label": "unknown",
        "events": [],
        "triggers": 0,
        "interventions": 0,
        "verifier_calls": 0,
        "abstentions": 0,
        "fallbacks": 0,
        "diverged": 0,
        "stac_max": float("nan"),
        "stac_cum": float("nan"),
        "latency": latency,
        "wall_s": 0.0,
        "error": None,
    }
    unknown = set(fields) - set(RECORD_FIELDS) - {"extra", "faults"}
    if unknown:
        raise ValueError(f"unknown record fields {sorted(unknown)}; known: {list(RECORD_FIELDS)}")
    record.update(fields)
    validate_record(record)
    return record  # type: ignore[return-value]


def validate_record(record: dict[str, Any]) -> None:
    """Checks that ``record`` has every schema field with a value of the right type.

    Raises:
        ValueError: naming the missing fields, or the field and the bad value.

    Example:
        >>> record = make_record(arm="base", task="T", episode_id=0, seed=0)
        >>> del record["wall_s"]
        >>> validate_record(record)
        Traceback (most recent call last):
        ...
        ValueError: record ('base', 'T', 0) lacks fields ['wall_s']
    """
    missing = [name for name in RECORD_FIELDS if name not in record]
    if missing:
        ident = tuple(record.get(k, "?") for k in ("arm", "task", "episode_id"))
        raise ValueError(f"record {ident} lacks fields {missing}")
    for name in _INT_FIELDS:
        if isinstance(record[name], (bool, np.bool_)) or not isinstance(record[name], (int, np.integer)):
            raise ValueError(f"record field `{name}` must be an int, got {record[name]!r}")
    for name in _FLOAT_FIELDS:
        if isinstance(record[name], (bool, np.bool_)) or not isinstance(
            record[name], (int, float, np.number)
        ):  # NOTE: a null read back from disk is turned into NaN before this check (_read_jsonl)
            raise ValueError(f"record field `{name}` must be a float, got {record[name]!r}")
    for name in _BOOL_FIELDS:
        if not isinstance(record[name], (bool, np.bool_)):
            raise ValueError(f"record field `{name}` must be a bool, got {record[name]!r}")
    for name in _STR_FIELDS:
        if not isinstance(record[name], str):
            raise ValueError(f"record field `{name}` must be a str, got {record[name]!r}")
    if not isinstance(record["events"], (list, tuple)):
        raise ValueError(f"record field `events` must be a list of str, got {record['events']!r}")
    if record["error"] is not None and not isinstance(record["error"], str):
        raise ValueError(f"record field `error` must be a str or None, got {record['error']!r}")
    faults = record.get("faults", {})
    if not isinstance(faults, dict) or not all(
        isinstance(k, str) and isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0
        for k, v in faults.items()
    ):
        raise ValueError(f"record field `faults` must map str to counts >= 0, got {faults!r}")
    latency = record["latency"]
    if not isinstance(latency, dict) or any(name not in latency for name in LATENCY_FIELDS):
        raise ValueError(
            f"record field `latency` must be a dict with keys {list(LATENCY_FIELDS)}, got {latency!r}"
        )


def _json_default(value: Any) -> Any:
    """Converts numpy (and torch) scalars and arrays, paths and dataclasses for ``json.dumps``."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if hasattr(value, "detach") and hasattr(value, "tolist"):  # torch tensor, without importing torch
        return value.detach().cpu().tolist()
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON: {value!r}")


def _finite(obj: Any) -> Any:
    """``obj`` with every NaN / infinite float replaced by None (strict JSON has no NaN)."""
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _finite(dataclasses.asdict(obj))
    return obj


def _dumps(obj: Any, **kwargs: Any) -> str:
    """Strict JSON (``allow_nan=False``): non-finite floats become ``null``."""
    return json.dumps(_finite(obj), allow_nan=False, default=_json_default, **kwargs)


class DiskFull(RuntimeError):
    """A write found its filesystem full; the file was left whole (its last complete line, or as before)."""


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is the OS saying the filesystem (or the user's quota) is full."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def _disk_full(path: Path | str, exc: OSError) -> DiskFull:
    return DiskFull(f"no space left on the device of {path} ({exc.strerror or exc}); what was written before "
                    "is kept whole: free space, then rerun with --resume")


def append_line(path: str | os.PathLike[str], line: str, *, fsync: bool = True) -> None:
    """Appends ``line`` (one text line ending in a newline) to ``path`` whole, or not at all.

    A write that fails part-way (a full disk writes some bytes, then raises) cuts the file back to
    its size before the call, so no half line stays behind.

    Raises:
        DiskFull: the filesystem (or quota) is full; the file is as it was.
        OSError: any other failed write, after the same cut.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "a.jsonl"
        >>> append_line(path, '{"a": 1}\\n'); append_line(path, '{"a": 2}\\n')
        >>> path.read_text().splitlines()
        ['{"a": 1}', '{"a": 2}']
    """
    if not line.endswith("\n"):
        raise ValueError(f"`line` must end with a newline, got {line[-20:]!r}")
    data = line.encode("utf-8")
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        start = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if fsync:
                os.fsync(fd)
        except OSError as exc:
            try:
                os.ftruncate(fd, start)  # NOTE: shrinking needs no free space
            except OSError:
                logger.exception("could not cut %s back to %d bytes", path, start)
            if is_disk_full(exc):
                raise _disk_full(path, exc) from None
            raise
    finally:
        os.close(fd)


class RunLocked(RuntimeError):
    """Another live process holds the run folder's lock (its pid is in the message and in ``pid``)."""

    def __init__(self, message: str, pid: int | None = None) -> None:
        super().__init__(message)
        self.pid = pid


class RunLock:
    """The one-writer lock of a run folder: an exclusive ``fcntl.flock`` on ``<out>/.lock``.

    The kernel releases the lock when its holder exits or is killed, so a stale lock cannot block:
    the next run takes it over, and since a clean release empties the file, a pid still written
    there names a holder that ended without releasing it (logged). Acquiring a folder this process
    already holds nests (a count), so ``eve-eval``'s preflight and :func:`~eve_gym.eval.evaluate.run_eval`
    can both hold it.

    Example:
        >>> import tempfile
        >>> with RunLock(tempfile.mkdtemp()) as lock:
        ...     lock.holder() == os.getpid()
        True
    """

    _held: dict[str, list[int]] = {}  # real path of the lock file -> [fd, depth]

    def __init__(self, out_dir: str | os.PathLike[str]) -> None:
        self.path = Path(out_dir) / LOCK_NAME

    def _key(self) -> str:
        return os.path.realpath(self.path)

    def acquire(self) -> RunLock:
        """Takes the lock, or raises :class:`RunLocked` naming the live holder's pid."""
        held = RunLock._held.get(self._key())
        if held is not None:
            held[1] += 1
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            os.close(fd)
            pid = _lock_pid(text)
            raise RunLocked(f"{self.path.parent} is being written by another process (pid "
                            f"{pid if pid is not None else 'unknown'}"
                            f"{', ' + text.partition(' since ')[2] if ' since ' in text else ''}); wait for it "
                            "to end, or pick another folder", pid) from None
        except BaseException:
            os.close(fd)
            raise
        previous = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        if previous:
            logger.warning("%s: took over the lock of pid %s, which ended without releasing it (killed?)",
                           self.path.parent, _lock_pid(previous))
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} host {socket.gethostname()} since "
                          f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}\n".encode(), 0)
        except OSError:  # a full disk: the lock holds, only its note is missing
            logger.warning("%s: could not write the holder's pid into the lock file", self.path.parent)
        RunLock._held[self._key()] = [fd, 1]
        return self

    def release(self) -> None:
        held = RunLock._held.get(self._key())
        if held is None:
            return
        held[1] -= 1
        if held[1] > 0:
            return
        del RunLock._held[self._key()]
        fd = held[0]
        try:
            os.ftruncate(fd, 0)  # a clean release: no pid left behind
        except OSError:
            pass
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def holder(self) -> int | None:
        """The pid written in the lock file (this process's while it holds it), or None."""
        try:
            return _lock_pid(self.path.read_text(encoding="utf-8", errors="replace"))
        except OSError:
            return None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _lock_pid(text: str) -> int | None:
    parts = text.split()
    return int(parts[1]) if len(parts) > 1 and parts[0] == "pid" and parts[1].isdigit() else None


def _atomic_write_text(path: Path, text: str) -> None:
    """Writes ``text`` to a temp file next to ``path``, fsyncs it and renames it over ``path``.

    Raises:
        DiskFull: the filesystem is full (``path`` is left as it was).
    """
    write_file_atomic(path, text.encode("utf-8"))


def write_file_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Writes ``data`` to a temp file next to ``path``, fsyncs it and renames it over ``path``.

    A failed write (a full disk) leaves ``path`` as it was and no temp file behind.

    Raises:
        DiskFull: the filesystem (or quota) is full.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # NOTE: mkstemp creates the file 0600; give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if is_disk_full(exc):
            raise _disk_full(path, exc) from None
        raise


class RunDirectory:
    """The files of one evaluation run: ``manifest.json``, ``episodes.jsonl``, ``summary.json``.

    Writes are crash-safe: the manifest and summary replace their file atomically, and each
    episode line is flushed and ``fsync``-ed before :meth:`append` returns. The manifest must be
    written before the first episode, so that no run directory holds episodes of unknown origin.

    Args:
        out_dir: the run's folder; created (with parents) if missing.

    Example:
        >>> import tempfile
        >>> run = RunDirectory(tempfile.mkdtemp())
        >>> run.append(make_record(arm="base", task="T", episode_id=0, seed=0))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        RuntimeError: write_manifest() must come before the first append() ...
    """

    def __init__(self, out_dir: str | os.PathLike[str]) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._tail_checked = False

    @property
    def manifest_path(self) -> Path:
        return self.out_dir / MANIFEST_NAME

    @property
    def episodes_path(self) -> Path:
        return self.out_dir / EPISODES_NAME

    @property
    def summary_path(self) -> Path:
        return self.out_dir / SUMMARY_NAME

    def write_manifest(self, manifest: dict[str, Any]) -> Path:
        """Writes ``manifest.json`` atomically (indented strict JSON) and returns its path."""
        _atomic_write_text(self.manifest_path, _dumps(manifest, indent=2, sort_keys=False) + "\n")
        return self.manifest_path

    def read_manifest(self) -> dict[str, Any] | None:
        """The manifest, or None if it has not been written."""
        if not self.manifest_path.exists():
            return None
        return json.loads(self.manifest_path.read_text(encoding="utf-8"))

    def append(self, record: EpisodeRecord | dict[str, Any]) -> None:
        """Validates ``record`` and appends it as one line of ``episodes.jsonl``, flushed and fsynced.

        Raises:
            RuntimeError: if the manifest has not been written yet.
            ValueError: if the record does not follow the schema.
        """
        if not self.manifest_path.exists():
            raise RuntimeError(f"write_manifest() must come before the first append() in {self.out_dir}")
        validate_record(dict(record))
        line = _dumps(record) + "\n"
        if not self._tail_checked:
            self._drop_partial_tail()
            self._tail_checked = True
        append_line(self.episodes_path, line)

    def _drop_partial_tail(self) -> int:
        """Cuts a last line without its newline (a crash mid-write) so new lines start cleanly.

        Returns the number of bytes dropped (0 when the file ends with a complete line).
        """
        path = self.episodes_path
        if not path.exists() or path.stat().st_size == 0:
            return 0
        with open(path, "rb+") as f:
            data = f.read()
            if data.endswith(b"\n"):
                return 0
            keep = data.rfind(b"\n") + 1
            logger.warning(
                "%s: repaired a half-written last line: dropped %d bytes (that episode will be rerun)",
                path,
                len(data) - keep,
            )
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
            return len(data) - keep

    def repair(self) -> int:
        """Drops a half-written last line of ``episodes.jsonl`` (logged); returns the bytes dropped.

        Called before resuming, so the episode whose line was cut is run again, not lost.
        """
        dropped = self._drop_partial_tail()
        self._tail_checked = True
        return dropped

    @property
    def compressed_path(self) -> Path:
        return self.out_dir / EPISODES_GZ_NAME

    def read_records(self) -> list[EpisodeRecord]:
        """All records of the folder: ``episodes.jsonl.gz``'s, then ``episodes.jsonl``'s, in file order; [] if none.

        A last line of ``episodes.jsonl`` that does not parse (a crash mid-write) is skipped with a
        logged warning; the compressed file is written whole, so every line of it must parse.

        Raises:
            ValueError: if a line other than the last does not parse, a record breaks the schema, or
                ``episodes.jsonl.gz`` is cut or not gzip.
        """
        return read_records(self.out_dir)

    def done_keys(self) -> set[tuple[str, str, int]]:
        """Keys ``(arm, task, episode_id)`` already recorded, for ``--resume``.

        A crashed episode (``error`` set) has a record and so counts as done.
        """
        return {record_key(r) for r in self.read_records()}

    def write_summary(self, summary: dict[str, Any]) -> Path:
        """Writes ``summary.json`` atomically (indented strict JSON, NaN as null) and returns its path."""
        _atomic_write_text(self.summary_path, _dumps(summary, indent=2) + "\n")
        return self.summary_path


def episodes_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The record files a run folder holds, in reading order: ``episodes.jsonl.gz``, then ``episodes.jsonl``.

    Example:
        >>> import tempfile
        >>> run = RunDirectory(tempfile.mkdtemp())
        >>> _ = run.write_manifest({}); run.append(make_record(arm="base", task="T", episode_id=0, seed=0))
        >>> [p.name for p in episodes_files(run.out_dir)]
        ['episodes.jsonl']
        >>> [p.name for p in episodes_files(compress_records(run.out_dir).parent)], len(run.read_records())
        (['episodes.jsonl.gz'], 1)
    """
    folder = Path(folder)
    return [p for p in (folder / EPISODES_GZ_NAME, folder / EPISODES_NAME) if p.is_file()]


def has_records(folder: str | os.PathLike[str]) -> bool:
    """Whether ``folder`` holds a record file (``episodes.jsonl`` or ``episodes.jsonl.gz``)."""
    return bool(episodes_files(folder))


def read_records(source: str | os.PathLike[str]) -> list[EpisodeRecord]:
    """The records of a run folder (both forms, :meth:`RunDirectory.read_records`) or of one record file.

    The one reader of records: ``source`` is a folder, an ``episodes.jsonl`` or an ``episodes.jsonl.gz``
    (any ``*.jsonl[.gz]`` of records); a missing folder or file gives []. Unlike ``RunDirectory``, it
    creates no folder.
    """
    source = Path(source)
    if source.is_dir():
        return [r for path in episodes_files(source) for r in _read_jsonl(path)]
    return _read_jsonl(source)


def read_text(path: str | os.PathLike[str]) -> str:
    """The UTF-8 text of ``path``, decompressed when its name ends in ``.gz``.

    Raises:
        ValueError: a ``.gz`` file that is cut or not gzip (one line naming it).
        OSError: the file cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    if path.suffix == ".gz":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise ValueError(f"{path}: not a whole gzip file ({exc})") from None
    return data.decode("utf-8")


def gzip_bytes(data: bytes) -> bytes:
    """``data`` gzip-compressed (level 9) with header mtime 0 and no file name: the same data, the same bytes.

    Example:
        >>> gzip.decompress(gzip_bytes(b"a\\n")) == b"a\\n", gzip_bytes(b"a\\n") == gzip_bytes(b"a\\n")
        (True, True)
    """
    return gzip.compress(data, compresslevel=9, mtime=0)


def compress_records(folder: str | os.PathLike[str]) -> Path:
    """Folds a run folder's records into ``episodes.jsonl.gz`` and removes its ``episodes.jsonl``; returns the path.

    The compressed file holds the folder's record lines byte for byte (those of an existing
    ``episodes.jsonl.gz`` first, then ``episodes.jsonl``'s), written atomically before the plain file
    is removed, so decompressing it gives back exactly the lines read.

    Raises:
        ValueError: the folder holds no records, or a record file does not read whole (a half-written
            last line: ``--resume`` the run first; a broken record).
    """
    folder = Path(folder)
    files = episodes_files(folder)
    if not files:
        raise ValueError(f"{folder}: no {EPISODES_NAME} to compress")
    texts = [read_text(p) for p in files]
    for path, text in zip(files, texts):
        _parse_lines(text, path, whole=True)  # NOTE: no half-written last line may go into a compressed file
    gz = folder / EPISODES_GZ_NAME
    write_file_atomic(gz, gzip_bytes("".join(texts).encode("utf-8")))
    (folder / EPISODES_NAME).unlink(missing_ok=True)
    return gz


def _read_jsonl(path: Path) -> list[EpisodeRecord]:
    if not path.exists():
        return []
    # NOTE: a compressed file is written whole (atomically), so a bad line in it is an error, never a cut write
    return _parse_lines(read_text(path), path, whole=path.suffix == ".gz")


def _parse_lines(text: str, path: Path, *, whole: bool) -> list[EpisodeRecord]:
    lines = text.split("\n")
    # A complete file ends with "\n", so the last element is "" unless the last line is partial.
    records: list[EpisodeRecord] = []
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        if i == len(lines) - 1:
            if whole:
                raise ValueError(f"{path}: line {i + 1} has no newline (a cut write)")
            # NOTE: no newline after it: the write was cut, even if the cut text happens to parse;
            # it is dropped before the next append, so it must not count as recorded.
            logger.warning("%s: skipping a half-written last line %d (no newline)", path, i + 1)
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == last and not whole:
                logger.warning("%s: skipping a truncated last line %d (%s)", path, i + 1, exc)
                continue
            raise ValueError(f"{path}: line {i + 1} is not valid JSON ({exc})") from exc
        for name in _FLOAT_FIELDS:
            if isinstance(record, dict) and name in record and record[name] is None:
                record[name] = float("nan")  # strict JSON wrote NaN as null
        if not isinstance(record, dict):
            raise ValueError(f"{path}: line {i + 1} is not a JSON object")
        try:
            validate_record(record)
        except ValueError as exc:
            raise ValueError(f"{path}: line {i + 1}: {exc}") from exc
        records.append(record)  # type: ignore[arg-type]
    return records


def _git_info() -> tuple[str, bool | None]:
    """``(commit, dirty)`` of the checkout eve_gym is imported from; ``("unknown", None)`` outside git."""
    cwd = Path(__file__).resolve().parent  # eve_gym/ (this module sits at its top)
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=30,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown", None
    return (commit or "unknown"), bool(status.strip())


def _library_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in _LIBRARIES:
        version = None
        for dist in (name, name.replace("_", "-")):
            try:
                version = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
        versions[name] = version
    return versions


def build_manifest(
    config: dict[str, Any] | Any,
    *,
    argv: Sequence[str],
    seeds: Iterable[int],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance of a run, for :meth:`RunDirectory.write_manifest`.

    Fields:

    * ``format_version`` (int): 1, bumped when the record schema changes.
    * ``config`` (dict): the resolved config (a dataclass is converted with ``asdict``).
    * ``eve_gym_version`` (str): ``eve_gym_version``.
    * ``git_commit`` (str): ``git rev-parse HEAD`` of the eve_gym checkout, ``"unknown"`` outside git.
    * ``git_dirty`` (bool | null): tracked files differ from the commit; null outside git.
    * ``argv`` (list[str]) and ``command`` (str, shell-quoted): the command line.
    * ``seeds`` (list[int]): the episode seeds of the run.
    * ``libraries`` (dict[str, str | null]): versions of torch, numpy, gymnasium, mani_skill,
      sapien and diffusers; null when not installed.
    * ``python`` (str), ``hostname`` (str), ``start_time`` (str, UTC ISO 8601).
    * ``numerics`` (dict): what chose the float results (``eve_gym.numerics.numerics_report``: whether the CPU
      kernels are pinned, the variables that pin them, torch's CPU capability, the CPU model).
    * ``extra`` (dict): ``extra`` as given, ``{}`` by default.

    Example:
        >>> m = build_manifest({"num_episodes": 2}, argv=["eve-eval", "--seed", "0"], seeds=[0, 1])
        >>> m["command"], m["seeds"], m["eve_gym_version"] == eve_gym_version
        ('eve-eval --seed 0', [0, 1], True)
        >>> sorted(m["libraries"])
        ['diffusers', 'gymnasium', 'mani_skill', 'numpy', 'sapien', 'torch']
    """
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    commit, dirty = _git_info()
    argv = [str(a) for a in argv]
    # Round-trip through JSON so the manifest holds plain types only (numpy scalars, paths, ...).
    return json.loads(
        _dumps(
            {
                "format_version": 1,
                "config": config,
                "eve_gym_version": eve_gym_version,
                "git_commit": commit,
                "git_dirty": dirty,
                "argv": argv,
                "command": shlex.join(argv),
                "seeds": [int(s) for s in seeds],
                "libraries": _library_versions(),
                "python": platform.python_version(),
                "hostname": socket.gethostname(),
                "start_time": datetime.now(timezone.utc).isoformat(),
                "numerics": numerics_report(),
                "extra": dict(extra or {}),
            }
        )
    )


def shard_episodes(num_episodes: int, shard_id: int, num_shards: int) -> list[int]:
    """Episode ids of one shard: episode ``i`` belongs to shard ``i % num_shards``.

    Args:
        num_episodes: episodes in the whole run, >= 0.
        shard_id: this shard, ``0 <= shard_id < num_shards``.
        num_shards: shards in all, >= 1.

    Raises:
        ValueError: naming the argument that is out of range.

    Example:
        >>> shard_episodes(10, 0, 3), shard_episodes(10, 2, 3)
        ([0, 3, 6, 9], [2, 5, 8])
    """
    for name, value in (("num_episodes", num_episodes), ("shard_id", shard_id), ("num_shards", num_shards)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"`{name}` must be an int, got {value!r}")
    if num_episodes < 0:
        raise ValueError(f"`num_episodes` must be >= 0, got {num_episodes}")
    if num_shards < 1:
        raise ValueError(f"`num_shards` must be >= 1, got {num_shards}")
    if not 0 <= shard_id < num_shards:
        raise ValueError(f"`shard_id` must be in [0, {num_shards}), got {shard_id}")
    return list(range(int(shard_id), int(num_episodes), int(num_shards)))


def without_timings(record: EpisodeRecord | dict[str, Any]) -> dict[str, Any]:
    """``record`` without the fields that never repeat between two runs of one episode (``latency``, ``wall_s``).

    Example:
        >>> without_timings({"arm": "eve", "length": 3, "latency": {"total_s": 1.0}, "wall_s": 2.0})
        {'arm': 'eve', 'length': 3}
    """
    return {k: v for k, v in record.items() if k not in _TIMING_FIELDS}


def _same_outcome(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two records of one key agree on everything but timings (NaN equals NaN)."""
    return _dumps(without_timings(a), sort_keys=True) == _dumps(without_timings(b), sort_keys=True)


def merge_runs(
    in_dirs: Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str], *, compress: bool = False
) -> dict[str, int]:
    """Merges the episodes of several run directories (shards, resumed runs) into ``out_dir``.

    Steps:

    1. Read every folder's records (``episodes.jsonl.gz``, then ``episodes.jsonl``) in the order of ``in_dirs``.
    2. Keep the first record of each key ``(arm, task, episode_id)``; a later one is a duplicate,
       and a duplicate that disagrees on any field but the timings (``latency``, ``wall_s``) is
       also a conflict (logged; the first record is kept).
    3. Write ``out_dir/manifest.json`` first: ``merged_from`` (one entry per input: ``path``,
       ``records`` read, and its ``manifest`` or null), ``merge_stats``, ``eve_gym_version``,
       ``created`` (UTC ISO 8601); then ``out_dir/episodes.jsonl`` (``episodes.jsonl.gz`` with
       ``compress``) sorted by ``(task, arm, episode_id)``, atomically; the record file of the other
       form is then removed from ``out_dir`` (its records, if ``out_dir`` was an input, are merged).

    Args:
        in_dirs: run directories; one without records contributes nothing.
        out_dir: where the merged run goes; may be one of ``in_dirs``.
        compress: write ``episodes.jsonl.gz`` (:func:`gzip_bytes`) instead of the plain file.

    Returns:
        ``{"records": unique records written, "duplicates": d, "conflicts": c}``.

    Raises:
        ValueError: if ``in_dirs`` is empty.
        RunLocked: another live process writes ``out_dir`` (nothing is written).
    """
    if not in_dirs:
        raise ValueError("`in_dirs` must name at least one run directory, got []")
    out = RunDirectory(out_dir)
    with RunLock(out_dir):
        return _merge_into(in_dirs, out, compress=compress)


def _merge_into(
    in_dirs: Sequence[str | os.PathLike[str]], out: RunDirectory, *, compress: bool = False
) -> dict[str, int]:
    out_dir = out.out_dir
    merged: dict[tuple[str, str, int], EpisodeRecord] = {}
    sources = []
    duplicates = conflicts = 0
    for in_dir in in_dirs:
        run = RunDirectory(in_dir)
        records = run.read_records()
        sources.append(
            # NOTE: relative to the merged folder: no absolute path of this machine in the outputs
            {"path": os.path.relpath(Path(in_dir).resolve(), Path(out_dir).resolve()), "records": len(records),
             "manifest": run.read_manifest()}
        )
        for record in records:
            key = record_key(record)
            if key not in merged:
                merged[key] = record
                continue
            duplicates += 1
            if not _same_outcome(dict(merged[key]), dict(record)):
                conflicts += 1
                logger.warning(
                    "merge: conflicting records for %s; keeping the first (from an earlier input)", key
                )
    stats = {"records": len(merged), "duplicates": duplicates, "conflicts": conflicts}
    out.write_manifest(
        {
            "merged_from": sources,
            "merge_stats": stats,
            "eve_gym_version": eve_gym_version,
            "created": datetime.now(timezone.utc).isoformat(),
        }
    )
    ordered = sorted(merged.values(), key=lambda r: (r["task"], r["arm"], int(r["episode_id"])))
    text = "".join(_dumps(r) + "\n" for r in ordered)
    if compress:
        write_file_atomic(out.compressed_path, gzip_bytes(text.encode("utf-8")))
        out.episodes_path.unlink(missing_ok=True)
    else:
        _atomic_write_text(out.episodes_path, text)
        out.compressed_path.unlink(missing_ok=True)
    return stats
