"""Checkpoints of the fusion service's learned state: written atomically, refused if damaged.

A :class:`FusionCheckpoint` holds the estimator's state (``OnlineCoherentSets.get_state``),
the assembler's tracked particles and snapshot count, the world time of the last snapshot
fused and the latest published sets. :func:`save` writes it atomically; :func:`load`
refuses, with a :class:`CheckpointError` naming the file, anything torn, corrupt, of
another version or not fitting together. Nothing is pickled. docs/fusion.md has the file
format."""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from estimator.assembly import SnapshotAssembler
from estimator.online import STATE_VERSION, OnlineCoherentSets, plain_params
from swarm.wire.schemas import MAX_TIME, CoherentSets, SchemaError

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "CheckpointError",
    "FusionCheckpoint",
    "WorldCheck",
    "check_compatible",
    "decode",
    "encode",
    "load",
    "restore_assembler",
    "save",
]

MAGIC = b"FLOWSWCK"
FORMAT_VERSION = 1
_HEADER = struct.Struct(">8sIQ32s")
HEADER_SIZE = _HEADER.size  # 52
MAX_STATE_BYTES = 4 * 1024**3
KIND = "flowswarm fusion checkpoint"
_DTYPES = ("<f8", "<i8")
# Parameters that change no result: a checkpoint made with another value still fits.
_IGNORED_PARAMS = ("blas_threads",)
# The estimator state's fitted arrays (OnlineCoherentSets.get_state) -> their names in the
# file (the estimator's attribute names of format version 1) and dimensions.
_FITTED_FIELDS = {
    "eigenvalues": ("eigenvalues_", 1),
    "eigenfunctions": ("eigenfunctions_", 2),
    "coefficients": ("_coefficients", 2),
    "value_scale": ("_value_scale", 1),
    "cluster_centers": ("cluster_centers_", 2),
    "labels": ("labels_", 1),
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""

    def __init__(self, path: object, problem: str):
        super().__init__(f"checkpoint {path}: {problem}")
        self.path = str(path)
        self.problem = problem


# --------------------------------------------------------------------------------------
# The service's state.


@dataclass(frozen=True, eq=False)
class FusionCheckpoint:
    """The fusion service's state after the snapshot at world time ``t`` was fused.

    ``tracked_ids`` are the assembler's tracked particles (the estimator's rows);
    ``index`` the index the assembler gives its next snapshot; ``fused`` the snapshots
    fused so far (the reference included); ``latest`` the last CoherentSets published
    (None right after the reference); ``written`` the wall-clock time of the capture.
    """

    estimator: Mapping[str, Any]  # OnlineCoherentSets.get_state()
    t: float
    tracked_ids: np.ndarray
    index: int
    fused: int
    latest: CoherentSets | None
    written: float

    @classmethod
    def capture(
        cls,
        estimator: OnlineCoherentSets,
        *,
        t: float,
        tracked_ids: np.ndarray,
        index: int,
        fused: int,
        latest: CoherentSets | None,
    ) -> FusionCheckpoint:
        return cls(
            estimator=estimator.get_state(),
            t=float(t),
            tracked_ids=tracked_ids,
            index=int(index),
            fused=int(fused),
            latest=latest,
            written=time.time(),
        )

    def build_estimator(self, where: object = "<state>") -> OnlineCoherentSets:
        """The estimator in this checkpoint; CheckpointError (naming ``where``) if its state
        does not fit together."""
        try:
            return OnlineCoherentSets.from_state(self.estimator)
        except ValueError as exc:
            raise CheckpointError(where, str(exc)) from None


def restore_assembler(assembler: SnapshotAssembler, checkpoint: FusionCheckpoint) -> None:
    """Put a fresh assembler where the checkpointed one was: tracking the same particles,
    every time up to the checkpoint's released, the next snapshot numbered on."""
    assembler.resume(checkpoint.tracked_ids, checkpoint.t, checkpoint.index)


def check_compatible(checkpoint: FusionCheckpoint, estimator: OnlineCoherentSets, where: object):
    """CheckpointError unless ``estimator`` has the checkpoint's parameters (those that
    change a result)."""
    saved = {k: v for k, v in checkpoint.estimator["params"].items() if k not in _IGNORED_PARAMS}
    wanted = {
        k: v for k, v in plain_params(estimator.get_params()).items() if k not in _IGNORED_PARAMS
    }
    differ = [
        f"{name}={saved.get(name)!r} (now {wanted.get(name)!r})"
        for name in sorted(set(saved) | set(wanted))
        if saved.get(name) != wanted.get(name)
    ]
    if differ:
        raise CheckpointError(
            where,
            "made by an estimator with other parameters: " + ", ".join(differ),
        )


STALE_AFTER = 10
"""Live messages after resuming that do not fit the checkpoint (none that does in
between) before it is refused as another world's."""


class WorldCheck:
    """Does the running world go on from ``checkpoint``? Shown the first live messages
    after resuming (``see``), it decides: it fits once one message is later than the
    checkpoint's world time and holds a tracked particle (or is a glider's fix); it does
    not after ``stale_after`` messages that are all earlier (a restarted world) or hold
    none of the tracked particles (another world). Thread-safe."""

    def __init__(self, checkpoint: FusionCheckpoint, stale_after: int = STALE_AFTER):
        self.t, self.tracked = checkpoint.t, checkpoint.tracked_ids
        self.stale_after = stale_after
        self.problem: str | None = None
        self.decided = False
        self._misfits = 0
        self._newest = -math.inf
        self._foreign = 0
        self._lock = threading.Lock()

    def see(self, t: float, ids: np.ndarray | None) -> str | None:
        """One live message (its world time, its particle ids or None); the problem if
        this message decided that the world is not the checkpoint's, else None."""
        foreign = ids is not None and not np.isin(ids, self.tracked).any()
        with self._lock:
            if self.decided:
                return None
            if t > self.t and not foreign:
                self.decided = True
                return None
            self._misfits += 1
            self._newest = max(self._newest, t)
            self._foreign += foreign
            if self._misfits < self.stale_after:
                return None
            self.decided = True
            if self._foreign == self._misfits:
                self.problem = (
                    f"none of the {self.tracked.size} particles it tracks is in the running "
                    f"world's last {self._misfits} messages: it belongs to another world"
                )
            else:
                self.problem = (
                    f"saved at world time t={self.t:g}, but the running world is at "
                    f"t={self._newest:g}: it belongs to an earlier run (the world restarted?)"
                )
            return self.problem


# --------------------------------------------------------------------------------------
# Bytes.


def _pack(array: np.ndarray | None) -> dict[str, Any] | None:
    if array is None:
        return None
    kind = np.asarray(array).dtype.kind
    dtype = "<i8" if kind in "iu" else "<f8"
    arr = np.ascontiguousarray(array, dtype=dtype)
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def encode(checkpoint: FusionCheckpoint) -> bytes:
    """The file's bytes: header, then the state."""
    e = checkpoint.estimator
    fitted = None
    if e["fitted"] is not None:
        fitted = {file: _pack(e["fitted"][name]) for name, (file, _) in _FITTED_FIELDS.items()}
    state = {
        "kind": KIND,
        "written": checkpoint.written,
        "t": checkpoint.t,
        "index": checkpoint.index,
        "fused": checkpoint.fused,
        "tracked_ids": _pack(checkpoint.tracked_ids),
        "latest": None if checkpoint.latest is None else checkpoint.latest.to_bytes(),
        "estimator": {
            "params": dict(e["params"]),
            "reference": _pack(e["reference"]),
            "n_eigenvectors": e["n_eigenvectors"],
            "landmark_order": _pack(e["landmark_order"]),
            "solver_digest": e["solver_digest"],
            "total": _pack(e["total"]),
            "weight": e["weight"],
            "count": e["count"],
            "n_snapshots": e["n_snapshots"],
            "rng_state": json.dumps(e["rng_state"]),  # 128-bit integers: JSON text
            "n_observed": e["n_observed"],
            "fitted": fitted,
        },
    }
    if e.get("set_count") is not None:  # n_sets="auto" only: [in force, proposed, streak]
        state["estimator"]["set_count"] = _pack(e["set_count"])  # absent otherwise, as in v1
    body = msgpack.packb(state, use_bin_type=True)
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(body), hashlib.sha256(body).digest())
    return header + body


class _Fields:
    """Typed access to one map of the state; errors name the file and the field."""

    def __init__(self, obj: object, where: object, name: str):
        if not isinstance(obj, dict):
            raise CheckpointError(where, f"{name} is not a map")
        self.obj, self.where, self.name = obj, where, name

    def _get(self, key: str, optional: bool = False) -> Any:
        if key not in self.obj:
            if optional:  # a field added later: a file written before it lacks it
                return None
            raise CheckpointError(self.where, f"field {self.name}.{key} is missing")
        return self.obj[key]

    def fail(self, key: str, problem: str) -> CheckpointError:
        return CheckpointError(self.where, f"field {self.name}.{key} {problem}")

    def int(self, key: str, optional: bool = False) -> int | None:
        value = self._get(key, optional)
        if value is None and optional:
            return None
        if type(value) is not int or value < 0:
            raise self.fail(key, f"must be a non-negative integer, got {value!r:.40}")
        return value

    def float(self, key: str, limit: float | None = None) -> float:
        value = self._get(key)
        if type(value) not in (int, float) or not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value!r:.40}")
        if limit is not None and abs(value) > limit:
            raise self.fail(key, f"must be within +-{limit:g}, got {value!r:.40}")
        return float(value)

    def str(self, key: str) -> str:
        value = self._get(key)
        if not isinstance(value, str):
            raise self.fail(key, "must be text")
        return value

    def map(self, key: str, optional: bool = False) -> _Fields | None:
        value = self._get(key, optional)
        if value is None and optional:
            return None
        return _Fields(value, self.where, f"{self.name}.{key}")

    def array(self, key: str, ndim: int, optional: bool = False) -> np.ndarray | None:
        value = self._get(key, optional)
        if value is None and optional:
            return None
        if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
            raise self.fail(key, "is not a packed array")
        dtype, shape, data = value["dtype"], value["shape"], value["data"]
        if dtype not in _DTYPES:
            raise self.fail(key, f"has dtype {dtype!r:.20}, expected one of {_DTYPES}")
        if (
            not isinstance(shape, list)
            or len(shape) != ndim
            or not all(type(s) is int and s >= 0 for s in shape)
        ):
            raise self.fail(key, f"has shape {shape!r:.40}, expected {ndim} sizes")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * 8:
            raise self.fail(key, f"holds the wrong number of bytes for shape {shape}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)


def decode(data: bytes, where: object = "<bytes>") -> FusionCheckpoint:
    """The checkpoint in ``data`` (a whole file); CheckpointError naming ``where``."""
    if len(data) < HEADER_SIZE:
        raise CheckpointError(
            where, f"truncated: {len(data)} bytes, shorter than the {HEADER_SIZE}-byte header"
        )
    magic, version, length, digest = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise CheckpointError(where, f"not a fusion checkpoint (starts with {magic!r})")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            where, f"format version {version}, this program reads version {FORMAT_VERSION}"
        )
    body = memoryview(data)[HEADER_SIZE:]
    if len(body) < length:
        raise CheckpointError(
            where,
            f"truncated: the header announces {length} bytes of state, the file holds "
            f"{len(body)} (a torn write?)",
        )
    if len(body) > length:
        raise CheckpointError(
            where, f"{len(body) - length} bytes after the {length} bytes of state the header says"
        )
    actual = hashlib.sha256(body).digest()
    if actual != digest:
        raise CheckpointError(
            where,
            f"checksum mismatch: the state's SHA-256 is {actual.hex()[:16]}..., the header "
            f"says {digest.hex()[:16]}...: the file is corrupt",
        )
    try:
        state = msgpack.unpackb(body, raw=False, strict_map_key=True, max_ext_len=0)
    except Exception as exc:  # msgpack raises many types
        raise CheckpointError(where, f"the state does not decode: {exc}") from None
    return _from_state(state, where)


def _from_state(state: object, where: object) -> FusionCheckpoint:
    top = _Fields(state, where, "state")
    if top.str("kind") != KIND:
        raise top.fail("kind", f"is {top.obj['kind']!r:.40}, expected {KIND!r}")
    est = top.map("estimator")
    assert est is not None
    params = est._get("params")
    if not isinstance(params, dict) or not all(isinstance(k, str) for k in params):
        raise est.fail("params", "must be a map of names")
    fitted_map = est.map("fitted", optional=True)
    fitted = None
    if fitted_map is not None:
        fitted = {
            name: fitted_map.array(file, ndim) for name, (file, ndim) in _FITTED_FIELDS.items()
        }
    try:
        rng_state = json.loads(est.str("rng_state"))
    except json.JSONDecodeError as exc:
        raise est.fail("rng_state", f"is not JSON: {exc}") from None
    if not isinstance(rng_state, dict):
        raise est.fail("rng_state", "is not a map")
    reference = est.array("reference", 2)
    assert reference is not None
    set_count = est.array("set_count", 1, optional=True)
    estimator = {
        "version": STATE_VERSION,  # the state of this file format's version
        "params": params,
        "reference": reference,
        "n_eigenvectors": est.int("n_eigenvectors"),
        "landmark_order": est.array("landmark_order", 1, optional=True),
        "solver_digest": est.str("solver_digest"),
        "total": est.array("total", 2, optional=True),
        "weight": est.float("weight"),
        "count": est.int("count"),
        "n_snapshots": est.int("n_snapshots"),
        "rng_state": rng_state,
        "n_observed": est.int("n_observed", optional=True),
        "fitted": fitted,
        "set_count": None if set_count is None else set_count.tolist(),
    }
    tracked = top.array("tracked_ids", 1)
    assert tracked is not None
    if tracked.size != reference.shape[0]:
        raise top.fail(
            "tracked_ids", f"holds {tracked.size} ids for {reference.shape[0]} reference rows"
        )
    if tracked.size and (tracked[0] < 0 or np.any(np.diff(tracked) <= 0)):
        raise top.fail("tracked_ids", "must be non-negative, sorted and unique")
    latest_bytes = top._get("latest")
    latest = None
    if latest_bytes is not None:
        if not isinstance(latest_bytes, bytes):
            raise top.fail("latest", "must be bytes")
        try:
            latest = CoherentSets.from_bytes(latest_bytes)
        except SchemaError as exc:
            raise top.fail("latest", f"is not a CoherentSets: {exc}") from None
    return FusionCheckpoint(
        estimator=estimator,
        t=top.float("t", limit=MAX_TIME),  # a world time, as the schemas bound it
        tracked_ids=tracked,
        index=top.int("index"),
        fused=top.int("fused"),
        latest=latest,
        written=top.float("written"),
    )


# --------------------------------------------------------------------------------------
# Files.


def save(path: str | Path, checkpoint: FusionCheckpoint) -> int:
    """Write ``checkpoint`` to ``path`` atomically; returns the bytes written.

    Temporary file in the same folder, fsync, rename over ``path``, fsync the folder. On
    any error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    data = encode(checkpoint)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                written = os.write(fd, view)
                view = view[written:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        folder = os.open(path.parent, os.O_RDONLY)
    except OSError:  # some file systems do not open folders: the rename is still atomic
        return len(data)
    try:
        os.fsync(folder)
    except OSError:
        pass
    finally:
        os.close(folder)
    return len(data)


def load(path: str | Path) -> FusionCheckpoint:
    """The checkpoint in ``path``; CheckpointError naming the file when it is refused.

    Its estimator is built by ``checkpoint.build_estimator(path)``, which may refuse it
    too (content that does not fit together): use nothing of a checkpoint before both
    succeeded.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > HEADER_SIZE + MAX_STATE_BYTES:
            raise CheckpointError(path, f"{size} bytes: larger than any checkpoint")
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(path, f"cannot read it: {exc.strerror or exc}") from None
    return decode(data, path)
