"""The launcher of ``swarm up``: one scenario run as supervised OS processes.

:class:`Launcher` starts the scenario's processes in order (the router, then its own
monitor client, then every service, the world last), waits for their ready lines and
presence tokens, supervises the run until it ends (a signal, the duration, the world done
and the fusion caught up, a failure) and stops every process; ``run()`` returns the exit
code and the summary (swarm.app.run_summary). docs/launcher.md says what it does step by
step, when a run ends and what its exit code means; swarm.app.up is its command line.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from estimator.compiled import warm_up
from swarm.app import run_summary
from swarm.app import scenario as scenario_mod
from swarm.app.children import POLL, Child, LineSink, kill_all, stop_group, wait_ready
from swarm.app.scenario import ProcessPlan, Scenario
from swarm.wire.session import StopSignal

log = logging.getLogger(__name__)

PRESENCE_TIMEOUT = 5.0  # waiting for the services' tokens after their ready lines


@dataclass
class Outcome:
    """What became of one planned process."""

    plan: ProcessPlan
    child: Child | None = None
    failure: str | None = None

    def to_dict(self) -> dict[str, Any]:
        child = self.child
        out: dict[str, Any] = {
            "name": self.plan.name,
            "role": self.plan.role,
            "exit_code": None if child is None else child.poll(),
            "ok": self.failure is None,
            "failure": self.failure,
            "started": child is not None,
            "pid": None if child is None else child.pid,
            "signals": [] if child is None else child.signals_sent,
            "ready_s": None
            if child is None or child.ready_at is None or not self.plan.ready
            else round(child.ready_at - child.started_at, 3),
            "argv": list(self.plan.argv),
        }
        return out


@dataclass
class RunResult:
    exit_code: int
    summary: dict[str, Any]
    outcomes: list[Outcome] = field(default_factory=list)


class StartupFailure(RuntimeError):
    """A process that could not start, died or never got ready while starting."""


class StartupInterrupted(RuntimeError):
    """A stop signal while starting: not a failure of any process."""


class Launcher:
    """Runs one scenario; ``run()`` returns a RunResult. See docs/launcher.md."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        duration: float | None = None,
        out: IO[str] | None = None,
        python: str = sys.executable,
        scenario_file: str | None = None,
        figure: Path | None = None,
        recorder: ProcessPlan | None = None,
    ):
        self.scenario = scenario
        self.figure = figure
        self.duration = scenario.duration if duration is None else duration
        self.python = python
        self.scenario_file = scenario_file
        self._tmp = Path(tempfile.mkdtemp(prefix="swarm-up-"))
        self.stats_file = self._tmp / "fusion_stats.json"
        self.plans = scenario_mod.plan(scenario, python=python, stats_file=self.stats_file)
        # A recorder hears the whole run: started before the services, stopped after them.
        self.recorder = recorder
        self.plans += () if recorder is None else (recorder,)
        width = max(len(p.name) for p in self.plans)
        self.sink = LineSink(out if out is not None else sys.stdout, width)
        self.outcomes = [Outcome(p) for p in self.plans]
        self.children: list[Child] = []
        self.monitor = None
        self._monitor_session = None
        self._presence_session = None
        self._stopper: StopSignal | None = None

    # ------------------------------------------------------------------ public

    def run(self, stop: threading.Event | None = None) -> RunResult:
        """Run the scenario until it ends; SIGINT/SIGTERM (main thread) or ``stop`` end it."""
        started = time.monotonic()
        ended_by = "?"
        run_started: float | None = None
        try:
            with StopSignal(event=stop) as stopper:
                self._stopper = stopper
                try:
                    self._start_all()
                    run_started = time.monotonic()
                    log.info(
                        "all %d processes ready; running for at most %g s (until %s)",
                        len(self.children),
                        self.duration,
                        self.scenario.until,
                    )
                    ended_by = self._supervise(run_started)
                except StartupFailure as exc:
                    ended_by = f"startup failed: {exc}"
                    log.error("%s", ended_by)
                except StartupInterrupted:
                    name = stopper.received.name if stopper.received else "stop event"
                    ended_by = f"signal {name} while starting"
                if stopper.received is not None and not ended_by.startswith("signal"):
                    ended_by = f"signal {stopper.received.name} ({ended_by})"
                log.info("stopping (%s)", ended_by)
                self._stop_all()
        except KeyboardInterrupt:
            log.error("interrupted again: killing every process")
            kill_all(self.children)
            ended_by = "interrupted twice"
            self._close_monitor()
        finally:
            kill_all(self.children)  # whatever happened, leave nothing behind
        stopped = time.monotonic()
        self._judge()
        summary = run_summary.summarise(
            self.scenario,
            scenario_file=self.scenario_file,
            ended_by=ended_by,
            wall_s=stopped - started,
            run_s=None if run_started is None else stopped - run_started,
            processes=[o.to_dict() for o in self.outcomes],
            recorder=self.monitor.recorder if self.monitor is not None else None,
            stats_file=self.stats_file,
            figure=self.figure,
        )
        exit_code = 0 if all(o.failure is None for o in self.outcomes) else 1
        if ended_by.startswith("startup failed") or ended_by == "interrupted twice":
            exit_code = 1
        summary["exit_code"] = exit_code
        shutil.rmtree(self._tmp, ignore_errors=True)
        return RunResult(exit_code, summary, self.outcomes)

    # ------------------------------------------------------------------ start

    def _start(self, outcome: Outcome) -> Child:
        plan = outcome.plan
        try:
            child = Child(plan, self.sink)
        except OSError as exc:
            outcome.failure = f"could not start: {exc}"
            raise StartupFailure(f"{plan.name} could not start: {exc}") from None
        outcome.child = child
        self.children.append(child)
        return child

    def _start_all(self) -> None:
        # Compiled once here: the services would otherwise each compile the estimator's
        # passes at once on a machine that never ran them (seconds each, within their ready
        # timeout); after that every process loads them from the cache.
        started = time.monotonic()
        warm_up()
        log.debug("estimator's compiled passes ready in %.1f s", time.monotonic() - started)
        stages = (scenario_mod.STAGE_ROUTER, scenario_mod.STAGE_SERVICES, scenario_mod.STAGE_WORLD)
        for stage in stages:
            batch = [
                o for o in self.outcomes if o.plan.stage == stage and o.plan is not self.recorder
            ]
            if batch:
                log.info("starting %s", ", ".join(o.plan.name for o in batch))
            children = [self._start(o) for o in batch]
            self._wait_ready(children)
            if stage == scenario_mod.STAGE_ROUTER:
                self._open_monitor()
                recorder = [o for o in self.outcomes if o.plan is self.recorder]
                self._wait_ready([self._start(o) for o in recorder])
            elif stage == scenario_mod.STAGE_SERVICES:
                self._wait_presence(children)

    def _wait_ready(self, children: Sequence[Child]) -> None:
        stopper = self._stopper
        assert stopper is not None
        timeout = self.scenario.ready_timeout
        waiting = wait_ready(
            children, timeout, stopper, check=lambda: self._check_alive(during_startup=True)
        )
        if not waiting:
            return
        if stopper.is_set():
            raise StartupInterrupted()
        for c in waiting:
            self._outcome(
                c
            ).failure = f"not ready within {timeout:g} s (no line matching {c.plan.ready!r})"
        names = ", ".join(c.name for c in waiting)
        raise StartupFailure(f"not ready within {timeout:g} s: {names}")

    def _open_monitor(self) -> None:
        s = self.scenario
        if s.world is None and s.replay is None and not s.runs_fusion and not s.wait_for:
            return
        from swarm.app.evaluation import Monitor
        from swarm.wire.session import SessionError, open_session

        try:
            conf = monitor_config(s)
        except ValueError as exc:
            raise StartupFailure(f"monitor: bad zenoh_args: {exc}") from None
        context = open_session(conf)
        try:
            session = context.__enter__()
        except SessionError as exc:
            raise StartupFailure(f"monitor: {exc}") from None
        self._monitor_session = context
        self.monitor = Monitor(session)
        self._presence_session = session
        log.info("monitor connected to %s", s.router_endpoint)

    def _wait_presence(self, children: Sequence[Child]) -> None:
        """Wait for the services' presence tokens (a warning if one does not come: its
        ready line was seen) and for the scenario's ``wait_for`` (a failure if absent)."""
        expected = {c.plan.presence for c in children if c.plan.presence and c.poll() is None}
        if self.monitor is None or not (expected or self.scenario.wait_for):
            return
        from swarm.wire.presence import PresenceWatcher, Process

        local = {Process(role, pid) for role, pid in expected}
        remote = {Process(role, pid) for role, pid in self.scenario.wait_for}
        stopper = self._stopper
        assert stopper is not None
        with PresenceWatcher(self._presence_session) as watcher:
            if not watcher.wait_until(lambda live: local <= live, PRESENCE_TIMEOUT):
                missing = ", ".join(sorted(map(str, local - watcher.live)))
                log.warning(
                    "no presence token within %g s from: %s (starting on)",
                    PRESENCE_TIMEOUT,
                    missing,
                )
            if not remote:
                return
            log.info("waiting for %s", ", ".join(sorted(map(str, remote))))
            deadline = time.monotonic() + self.scenario.ready_timeout
            while not watcher.wait_until(lambda live: remote <= live, POLL):
                self._check_alive(during_startup=True)
                if stopper.is_set():
                    raise StartupInterrupted()
                if time.monotonic() >= deadline:
                    missing = ", ".join(sorted(map(str, remote - watcher.live)))
                    raise StartupFailure(
                        f"wait_for: not present within {self.scenario.ready_timeout:g} s: {missing}"
                    )

    # ------------------------------------------------------------------ run

    def _outcome(self, child: Child) -> Outcome:
        return next(o for o in self.outcomes if o.child is child)

    def _check_alive(self, during_startup: bool = False) -> Child | None:
        """The first process that failed while running (and note it), or None."""
        for child in self.children:
            code = child.poll()
            if code is None or child.stop_requested or child.exited_early:
                continue
            if child.plan.oneshot and code == 0:
                if not child.finished:
                    child.finished = True
                    log.info("%s finished (exit code 0)", child.name)
                continue
            child.exited_early = True
            outcome = self._outcome(child)
            if child.plan.oneshot:
                outcome.failure = f"exited with code {code}"
            else:
                outcome.failure = f"exited with code {code} before the end"
            log.error("%s %s", child.name, outcome.failure)
            if during_startup:
                raise StartupFailure(f"{child.name} {outcome.failure}")
            return child
        return None

    def _supervise(self, run_started: float) -> str:
        stopper = self._stopper
        assert stopper is not None
        deadline = run_started + self.duration
        # The scenario's clock: the world, or a replay; the run is done when it says so.
        world = next((c for c in self.children if c.plan.done is not None), None)
        has_fusion = any(c.plan.role == "fusion" for c in self.children)
        expected_t = self.scenario.last_observed_t()
        others = [
            c for c in self.children if c.plan.role != "router" and c.plan is not self.recorder
        ]
        oneshots = [c for c in others if c.plan.oneshot]
        while True:
            if stopper.is_set():
                name = stopper.received.name if stopper.received else "stop event"
                return f"signal {name}"
            failed = self._check_alive()
            if failed is not None:
                return f"{failed.name} failed"
            now = time.monotonic()
            if now >= deadline:
                return f"duration {self.duration:g} s"
            if others and all(c.plan.oneshot and c.poll() == 0 for c in others):
                return "every process finished"
            if (
                self.scenario.until == "done"
                and world is not None
                and world.done.is_set()
                and all(c.poll() == 0 for c in oneshots)
                and self._caught_up(world, has_fusion, expected_t, now)
            ):
                return "done"
            stopper.wait(POLL)

    def _caught_up(
        self, world: Child, has_fusion: bool, expected_t: float | None, now: float
    ) -> bool:
        assert world.done_at is not None
        settle = self.scenario.settle
        if not has_fusion or self.monitor is None:
            return now - world.done_at >= settle
        recorder = self.monitor.recorder
        last = recorder.last_sets
        if last is not None and expected_t is not None:
            step = self.scenario.time_step
            assert step is not None
            if last.t >= expected_t - 1e-6 * step:
                log.info("fusion published sets for the last step (t=%g)", last.t)
                return True
        quiet_since = max(world.done_at, recorder.last_sets_monotonic or 0.0)
        if now - quiet_since >= settle:
            log.info("fusion quiet for %g s after the world was done", settle)
            return True
        return False

    # ------------------------------------------------------------------ stop

    def _stop_all(self) -> None:
        """The clients first, in the reverse of their start order, then the recorder (it
        records their leaving), then the monitor, then the router."""
        grace = self.scenario.stop_grace
        clients = [c for c in reversed(self.children) if c.plan.role != "router"]
        stop_group([c for c in clients if c.plan is not self.recorder], grace)
        stop_group([c for c in clients if c.plan is self.recorder], grace)
        self._close_monitor()
        stop_group([c for c in self.children if c.plan.role == "router"], grace)

    def _close_monitor(self) -> None:
        if self.monitor is not None:
            self.monitor.close()
        if self._monitor_session is not None:
            try:
                self._monitor_session.__exit__(None, None, None)
            except Exception as exc:  # closing must not hide the run's results
                log.warning("monitor session close: %s", exc)
            self._monitor_session = None

    # ------------------------------------------------------------------ results

    def _judge(self) -> None:
        for outcome in self.outcomes:
            child = outcome.child
            if outcome.failure is not None or child is None:
                continue
            code = child.poll()
            if code is None:
                outcome.failure = "still running after SIGKILL"
            elif code != 0:
                sent = f" after {', '.join(child.signals_sent)}" if child.signals_sent else ""
                outcome.failure = f"exited with code {code}{sent}"
            if outcome.failure:
                log.error("%s %s", child.name, outcome.failure)


def monitor_config(scenario: Scenario):
    """The monitor's zenoh.Config: a client of the scenario's router with its zenoh_args."""
    from swarm.wire.config import add_zenoh_arguments, zenoh_config

    parser = _RaisingParser(prog="monitor", add_help=False)
    add_zenoh_arguments(parser)
    args = parser.parse_args(["-e", scenario.router_endpoint, *scenario.zenoh_args])
    return zenoh_config(args)


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        raise ValueError(message)
