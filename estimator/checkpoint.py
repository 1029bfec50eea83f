"""Checkpoints of the fusion service's learned state: written atomically, refused if damaged.

What a checkpoint holds (:class:`FusionCheckpoint`): the estimator's whole learned state
(its parameters, the reference positions, the solver's landmark order, the running mean,
the k-means random generator's state, the latest eigenpairs, cluster centres and labels,
which the next clustering starts from and is renumbered to), the assembler's state needed
to go on (the tracked particle ids, how many snapshots were handed on since the
reference), the world time of the last snapshot fused, and the latest published
CoherentSets. Open (unreleased) times are not kept: a resumed service asks the sensors
for every message after that world time (swarm.wire.history) and assembles them again.

Derived matrices are not stored but rebuilt from the reference and the landmark order
(the Nystrom features are n x m: 16 MB at 20,000 particles, where the rest of the state
is about 2 MB); a digest of them is stored and compared after the rebuild, and a
mismatch (another BLAS library rounding differently) is logged as a warning.

The file (all integers big-endian)::

    offset  size  field
    0       8     magic b"FLOWSWCK"
    8       4     format version (FORMAT_VERSION)
    12      8     length of the state, in bytes
    20      32    SHA-256 of the state
    52      ...   the state: one msgpack map (arrays as {dtype, shape, data} maps)

Nothing is pickled. :func:`load` refuses, with a :class:`CheckpointError` that names the
file and says what is wrong, a file that is not a checkpoint, of another format version,
shorter or longer than its header says (a torn write), whose checksum does not match (a
flipped byte), or whose content does not fit together; it builds everything apart first
and hands it over only when all of it checked out, so a refused file never half-loads.
:func:`save` writes a temporary file in the same folder, fsyncs it, renames it over the
old checkpoint and fsyncs the folder: a crash at any moment leaves the old checkpoint or
the new one, never a mix.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import struct
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from threadpoolctl import threadpool_limits

from swarm.wire.schemas import CoherentSets, SchemaError

from .accumulator import RunningMean
from .assembly import SnapshotAssembler, time_key
from .online import OnlineCoherentSets
from .solvers import ExactSolver, NystromSolver

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "CheckpointError",
    "EstimatorState",
    "FusionCheckpoint",
    "check_compatible",
    "decode",
    "encode",
    "load",
    "restore_assembler",
    "save",
]

log = logging.getLogger(__name__)

MAGIC = b"FLOWSWCK"
FORMAT_VERSION = 1
_HEADER = struct.Struct(">8sIQ32s")
HEADER_SIZE = _HEADER.size  # 52
MAX_STATE_BYTES = 4 * 1024**3
KIND = "flowswarm fusion checkpoint"
_DTYPES = ("<f8", "<i8")
_VECTORS = ("eigenvalues_", "_value_scale", "labels_")
# Parameters that change no result: a checkpoint made with another value still fits.
_IGNORED_PARAMS = ("blas_threads",)
_FITTED = (
    "eigenvalues_",
    "eigenfunctions_",
    "_coefficients",
    "_value_scale",
    "cluster_centers_",
    "labels_",
)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""

    def __init__(self, path: object, problem: str):
        super().__init__(f"checkpoint {path}: {problem}")
        self.path = str(path)
        self.problem = problem


# --------------------------------------------------------------------------------------
# The estimator's state.


@dataclass(frozen=True, eq=False)
class EstimatorState:
    """Everything an OnlineCoherentSets has learned, captured at one moment.

    ``capture`` copies references to the estimator's arrays (an update replaces them, it
    never writes into them) and the random generator's state, so it is cheap and stays
    consistent while the estimator goes on. ``build`` makes a new estimator from it.
    """

    params: Mapping[str, Any]
    reference: np.ndarray
    n_eigenvectors: int
    landmark_order: np.ndarray | None  # nystrom only
    solver_digest: str
    total: np.ndarray | None
    weight: float
    count: int
    n_snapshots: int
    rng_state: Mapping[str, Any]
    n_observed: int | None
    fitted: Mapping[str, np.ndarray] | None  # _FITTED, once a later snapshot was absorbed

    @classmethod
    def capture(cls, estimator: OnlineCoherentSets) -> EstimatorState:
        if not hasattr(estimator, "solver_"):
            raise ValueError("the estimator has no reference yet: nothing to checkpoint")
        params = _plain_params(estimator.get_params())
        solver = estimator.solver_
        rng_state = estimator._rng.bit_generator.state
        try:
            json.dumps(rng_state)
        except TypeError:
            raise ValueError(
                f"cannot checkpoint a {rng_state.get('bit_generator')} generator state"
            ) from None
        fitted = None
        if hasattr(estimator, "labels_"):
            fitted = {name: getattr(estimator, name) for name in _FITTED}
        acc = estimator.accumulator_
        return cls(
            params=params,
            reference=estimator.reference_,
            n_eigenvectors=int(estimator.n_eigenvectors_),
            landmark_order=getattr(solver, "landmark_order", None),
            solver_digest=_solver_digest(solver),
            total=acc.total,
            weight=float(acc.weight),
            count=int(acc.count),
            n_snapshots=int(estimator.n_snapshots_),
            rng_state=rng_state,
            n_observed=getattr(estimator, "n_observed_", None),
            fitted=fitted,
        )

    def build(self, where: object = "<state>") -> OnlineCoherentSets:
        """A new estimator in this state; CheckpointError (naming ``where``) if it does not
        fit together."""
        params = _estimator_params(self.params)
        for name, low in (("random_state", 0), ("blas_threads", 1)):
            value = params.get(name)
            if not (value is None or (type(value) is int and value >= low)):
                raise CheckpointError(
                    where, f"parameter {name}={value!r:.40} is not an integer >= {low} or None"
                )
        try:
            est = OnlineCoherentSets(**params)
        except TypeError as exc:
            raise CheckpointError(where, f"estimator parameters do not fit: {exc}") from None
        with threadpool_limits(est.blas_threads, user_api="blas"):
            try:
                est._start(self.reference)
            except (TypeError, ValueError) as exc:  # a parameter of the wrong type, too
                raise CheckpointError(where, f"the estimator refuses it: {exc}") from None
            solver = est.solver_
            if isinstance(solver, NystromSolver):
                if self.landmark_order is None:
                    raise CheckpointError(where, "a nystrom estimator without landmark order")
                order = self.landmark_order
                n = self.reference.shape[0]
                if order.shape != (n,) or not np.array_equal(np.sort(order), np.arange(n)):
                    raise CheckpointError(where, f"landmark order is not a permutation of {n}")
                if not np.array_equal(solver.landmark_order, order):
                    solver = NystromSolver(
                        solver.kernel,
                        est.reference_,
                        eps=solver.eps,
                        scale_eps=solver.scale_eps,
                        centre=solver.centre,
                        n_features=est.n_features,
                        rng=_FixedOrder(order),
                    )
                    est.solver_ = solver
        if _solver_digest(solver) != self.solver_digest:
            log.warning(
                "checkpoint %s: the rebuilt solver differs from the one checkpointed (another "
                "BLAS library?); the sets may differ in the last digits from an uninterrupted run",
                where,
            )
        if self.n_eigenvectors != est.n_eigenvectors_:
            raise CheckpointError(
                where, f"n_eigenvectors {self.n_eigenvectors} != {est.n_eigenvectors_}"
            )
        size = _term_size(solver, self.reference.shape[0])
        if self.total is not None:
            if self.total.shape != (size, size):
                raise CheckpointError(
                    where, f"running mean has shape {self.total.shape}, expected {(size, size)}"
                )
            if not (math.isfinite(self.weight) and self.weight > 0):
                raise CheckpointError(where, f"running mean weight {self.weight} is not > 0")
        est.accumulator_ = RunningMean(
            None if self.total is None else self.total.copy(), self.weight, self.count
        )
        est.n_snapshots_ = self.n_snapshots
        est._rng = _generator(self.rng_state, where)
        if self.fitted is not None:
            self._check_fitted(where, est)
            for name, value in self.fitted.items():
                setattr(est, name, value.copy())
            est.n_observed_ = int(self.n_observed or 0)
        elif self.n_snapshots:
            raise CheckpointError(where, f"{self.n_snapshots} snapshots absorbed but no labels")
        return est

    def _check_fitted(self, where: object, est: OnlineCoherentSets) -> None:
        fitted = self.fitted
        assert fitted is not None
        n = self.reference.shape[0]
        k = fitted["eigenvalues_"].shape[0]
        expected = {
            "eigenvalues_": (k,),
            "eigenfunctions_": (n, k),
            "_value_scale": (k,),
            "cluster_centers_": (est.n_sets, k),
            "labels_": (n,),
        }
        for name, shape in expected.items():
            if fitted[name].shape != shape:
                raise CheckpointError(where, f"{name} has shape {fitted[name].shape}, not {shape}")
        coefficients = fitted["_coefficients"]
        if coefficients.ndim != 2 or coefficients.shape[1] != k:
            raise CheckpointError(where, f"_coefficients has shape {coefficients.shape}")
        labels = fitted["labels_"]
        if labels.size and (labels.min() < 0 or labels.max() >= est.n_sets):
            raise CheckpointError(where, f"labels outside [0, {est.n_sets})")


class _FixedOrder:
    """Stands in for the landmark generator when rebuilding a solver: the saved order."""

    def __init__(self, order: np.ndarray):
        self._order = order

    def permutation(self, n: int) -> np.ndarray:
        assert n == self._order.size
        return self._order.copy()


_DIGESTS: weakref.WeakKeyDictionary[object, str] = weakref.WeakKeyDictionary()


def _solver_digest(solver: object) -> str:
    """SHA-256 of the matrices a solver derives from the reference (computed once per solver:
    they never change after the reference)."""
    digest = _DIGESTS.get(solver)
    if digest is None:
        h = hashlib.sha256()
        if isinstance(solver, NystromSolver):
            parts = [solver.features_x, solver.gram_features_x, solver.feature_mean]
        elif isinstance(solver, ExactSolver):
            parts = [solver.gram_x]
        else:
            raise ValueError(f"cannot checkpoint a {type(solver).__name__}")
        for part in parts:
            h.update(np.ascontiguousarray(part, dtype="<f8").tobytes())
        digest = h.hexdigest()
        _DIGESTS[solver] = digest
    return digest


def _term_size(solver: object, n: int) -> int:
    if isinstance(solver, NystromSolver):
        return solver.features_x.shape[1]
    return n


def _generator(state: Mapping[str, Any], where: object) -> np.random.Generator:
    name = state.get("bit_generator") if isinstance(state, Mapping) else None
    if name not in ("PCG64", "PCG64DXSM", "Philox", "SFC64"):
        raise CheckpointError(where, f"unsupported random generator {name!r}")
    bit_generator = getattr(np.random, name)()
    try:
        bit_generator.state = dict(state)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise CheckpointError(where, f"random generator state is refused: {exc}") from None
    return np.random.Generator(bit_generator)


def _plain_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """get_params() as plain values (tuples as lists); an int or None random_state only."""
    out: dict[str, Any] = {}
    for name, value in params.items():
        if isinstance(value, tuple):
            value = list(value)
        elif isinstance(value, np.generic):
            value = value.item()
        if name == "random_state" and not (value is None or isinstance(value, int)):
            raise ValueError("only an estimator seeded with an int (or None) can be checkpointed")
        out[name] = value
    return out


def _estimator_params(params: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(params)
    if isinstance(out.get("period"), list):
        out["period"] = tuple(out["period"])
    return out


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

    estimator: EstimatorState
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
            estimator=EstimatorState.capture(estimator),
            t=float(t),
            tracked_ids=tracked_ids,
            index=int(index),
            fused=int(fused),
            latest=latest,
            written=time.time(),
        )

    def build_estimator(self, where: object = "<state>") -> OnlineCoherentSets:
        return self.estimator.build(where)


def restore_assembler(assembler: SnapshotAssembler, checkpoint: FusionCheckpoint) -> None:
    """Put a fresh assembler where the checkpointed one was: tracking the same particles,
    every time up to the checkpoint's released, the next snapshot numbered on.

    (The assembler has no public way to be set; this writes its private state and a test
    checks it against the assembler's own behaviour.)
    """
    if assembler.tracked_ids is not None or assembler.open_times:
        raise ValueError("restore_assembler needs a fresh assembler")
    ids = np.array(checkpoint.tracked_ids, dtype=np.int64)
    ids.flags.writeable = False
    assembler._tracked = ids
    assembler._last_released = time_key(checkpoint.t)
    assembler._index = checkpoint.index


def check_compatible(checkpoint: FusionCheckpoint, estimator: OnlineCoherentSets, where: object):
    """CheckpointError unless ``estimator`` has the checkpoint's parameters (those that
    change a result)."""
    saved = {k: v for k, v in checkpoint.estimator.params.items() if k not in _IGNORED_PARAMS}
    wanted = {
        k: v for k, v in _plain_params(estimator.get_params()).items() if k not in _IGNORED_PARAMS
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
    fitted = None if e.fitted is None else {k: _pack(v) for k, v in e.fitted.items()}
    state = {
        "kind": KIND,
        "written": checkpoint.written,
        "t": checkpoint.t,
        "index": checkpoint.index,
        "fused": checkpoint.fused,
        "tracked_ids": _pack(checkpoint.tracked_ids),
        "latest": None if checkpoint.latest is None else checkpoint.latest.to_bytes(),
        "estimator": {
            "params": dict(e.params),
            "reference": _pack(e.reference),
            "n_eigenvectors": e.n_eigenvectors,
            "landmark_order": _pack(e.landmark_order),
            "solver_digest": e.solver_digest,
            "total": _pack(e.total),
            "weight": e.weight,
            "count": e.count,
            "n_snapshots": e.n_snapshots,
            "rng_state": json.dumps(e.rng_state),  # 128-bit integers: JSON text
            "n_observed": e.n_observed,
            "fitted": fitted,
        },
    }
    body = msgpack.packb(state, use_bin_type=True)
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(body), hashlib.sha256(body).digest())
    return header + body


class _Fields:
    """Typed access to one map of the state; errors name the file and the field."""

    def __init__(self, obj: object, where: object, name: str):
        if not isinstance(obj, dict):
            raise CheckpointError(where, f"{name} is not a map")
        self.obj, self.where, self.name = obj, where, name

    def _get(self, key: str) -> Any:
        if key not in self.obj:
            raise CheckpointError(self.where, f"field {self.name}.{key} is missing")
        return self.obj[key]

    def fail(self, key: str, problem: str) -> CheckpointError:
        return CheckpointError(self.where, f"field {self.name}.{key} {problem}")

    def int(self, key: str, optional: bool = False) -> int | None:
        value = self._get(key)
        if value is None and optional:
            return None
        if type(value) is not int or value < 0:
            raise self.fail(key, f"must be a non-negative integer, got {value!r:.40}")
        return value

    def float(self, key: str) -> float:
        value = self._get(key)
        if type(value) not in (int, float) or not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value!r:.40}")
        return float(value)

    def str(self, key: str) -> str:
        value = self._get(key)
        if not isinstance(value, str):
            raise self.fail(key, "must be text")
        return value

    def map(self, key: str, optional: bool = False) -> _Fields | None:
        value = self._get(key)
        if value is None and optional:
            return None
        return _Fields(value, self.where, f"{self.name}.{key}")

    def array(self, key: str, ndim: int, optional: bool = False) -> np.ndarray | None:
        value = self._get(key)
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
        fitted = {name: fitted_map.array(name, 1 if name in _VECTORS else 2) for name in _FITTED}
    try:
        rng_state = json.loads(est.str("rng_state"))
    except json.JSONDecodeError as exc:
        raise est.fail("rng_state", f"is not JSON: {exc}") from None
    if not isinstance(rng_state, dict):
        raise est.fail("rng_state", "is not a map")
    reference = est.array("reference", 2)
    assert reference is not None
    estimator = EstimatorState(
        params=params,
        reference=reference,
        n_eigenvectors=est.int("n_eigenvectors"),
        landmark_order=est.array("landmark_order", 1, optional=True),
        solver_digest=est.str("solver_digest"),
        total=est.array("total", 2, optional=True),
        weight=est.float("weight"),
        count=est.int("count"),
        n_snapshots=est.int("n_snapshots"),
        rng_state=rng_state,
        n_observed=est.int("n_observed", optional=True),
        fitted=fitted,
    )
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
        t=top.float("t"),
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
