"""The fusion service's checkpoint writer: a thread of its own, so that writing a file
never delays an update (the file format is estimator.checkpoint)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from estimator.checkpoint import FusionCheckpoint
from estimator.checkpoint import save as save_checkpoint
from estimator.checks import positive_int
from estimator.fuser import UPDATE_HISTORY, summarise_ms

log = logging.getLogger(__name__)


class CheckpointWriter:
    """Writes checkpoints to ``path`` from a thread of its own (estimator.checkpoint.save).

    ``offer`` never waits: a checkpoint offered while another is being written waits in a
    single slot, and a newer one replaces it (counted ``superseded``). A failed write is
    logged and counted, never raised: the service goes on, with the previous checkpoint
    left intact. ``close`` writes what is waiting, then stops. Temporary files left by a
    writer that was killed mid-write are removed at start.
    """

    def __init__(self, path: Path, every: int):
        self.path = Path(path)
        self.every = positive_int("--checkpoint-every", every)
        self.written = 0
        self.failed = 0
        self.superseded = 0
        self.last_t: float | None = None
        self.last_bytes = 0
        self.final_failed = False  # the write at close failed: the state at exit is lost
        self._final: FusionCheckpoint | None = None
        self.write_ms: deque[float] = deque(maxlen=UPDATE_HISTORY)
        self._cond = threading.Condition()
        self._pending: FusionCheckpoint | None = None
        self._stopping = False
        for stale in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            log.info("removing %s, left by a checkpoint write that did not finish", stale)
            stale.unlink(missing_ok=True)
        self._thread = threading.Thread(target=self._loop, name="fusion checkpoints", daemon=True)
        self._thread.start()

    def offer(self, checkpoint: FusionCheckpoint) -> None:
        with self._cond:
            if self._pending is not None:
                self.superseded += 1
            self._pending = checkpoint
            self._cond.notify()

    def close(self, final: FusionCheckpoint | None = None) -> None:
        """Write ``final`` (if given) or what is waiting, then stop the thread."""
        if final is not None:
            self._final = final
            self.offer(final)
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout=60.0)
        if self._thread.is_alive():
            log.error("the checkpoint writer did not stop")

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stopping)
                checkpoint, self._pending = self._pending, None
                if checkpoint is None:
                    return
            self._write(checkpoint)

    def _write(self, checkpoint: FusionCheckpoint) -> None:
        started = time.perf_counter()
        try:
            size = save_checkpoint(self.path, checkpoint)
        except Exception as exc:  # a full disk must not stop the fusion
            self.failed += 1
            if checkpoint is self._final:  # always said: the state at exit is lost
                self.final_failed = True
                log.error(
                    "cannot write the last checkpoint %s at exit (t=%g): %s",
                    self.path, checkpoint.t, exc,
                )  # fmt: skip
            elif self.failed <= 5 or self.failed % 100 == 0:
                log.error(
                    "cannot write checkpoint %s (%d failures): %s", self.path, self.failed, exc
                )
            return
        elapsed = (time.perf_counter() - started) * 1e3
        self.write_ms.append(elapsed)
        self.written += 1
        self.last_t, self.last_bytes = checkpoint.t, size
        log.log(
            logging.INFO if self.written == 1 else logging.DEBUG,
            "checkpoint written: %s at t=%g (%d snapshots fused, %d bytes, %.1f ms)",
            self.path,
            checkpoint.t,
            checkpoint.fused,
            size,
            elapsed,
        )

    def stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "every": self.every,
            "written": self.written,
            "failed": self.failed,
            "superseded": self.superseded,
            "last_t": self.last_t,
            "last_bytes": self.last_bytes,
            "write_ms": summarise_ms(self.write_ms),
        }
