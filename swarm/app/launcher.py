"""`swarm up SCENARIO.toml`: run a whole scenario as supervised OS processes.

What it does, in order:

1. Reads and validates the scenario (swarm/scenario.py) and derives every command line
   from it (``--dry-run`` prints them and stops).
2. Starts the router and waits for its "ready" line; then opens the monitor, a zenoh
   client of its own (swarm/evaluation.py), if the scenario has a world or a fusion.
3. Starts every service (fusion, observers, gliders, extra ``[[process]]`` entries) at
   once, waits for each one's ready line and then for their presence tokens, so that
   every subscriber is in place; then starts the world last, so nobody misses its
   first steps. Each process is ``sys.executable -m swarm.cli ...``, unbuffered, in a
   session of its own (a Ctrl-C in the terminal reaches only the launcher, which then
   stops each process exactly once).
4. Streams every output line of every process to stdout, prefixed with its name
   (``observer/west | ...``). The launcher's own messages go through logging (stderr).
5. Runs until the first of:
   - Ctrl-C or SIGTERM;
   - ``duration`` seconds (the scenario's, or ``--duration``) after every process was
     ready, a hard cap;
   - with ``until = "done"`` (the default) and a world: the world has logged "world
     done", every ``oneshot`` process has finished (a planner whose boats are still on
     their way keeps the run going), and the fusion has caught up, i.e. it published
     sets for the last step an observer looks at, or published nothing new for
     ``settle`` seconds (a fusion that holds back its last snapshots must not keep the
     run going). Without a fusion, ``settle`` seconds after "world done";
   - a process failing: a service that exits (whatever its code) or a ``oneshot``
     process that exits non-zero. The others are then stopped at once;
   - every process other than the router being a ``oneshot`` that has finished.
6. Stops every process: SIGINT, then SIGTERM after ``stop_grace`` seconds, then
   SIGKILL; the clients first, then the monitor, then the router.
7. Writes the summary (``--summary FILE.json``, and logged): every process's exit
   code and what went wrong, and the fusion's figures (see swarm/evaluation.py).

Exit code: 0 when every process ran until it was stopped and then exited 0 (a Ctrl-C
included), 1 when any failed (non-zero exit code, died before the end, did not stop
within the grace period, never got ready), 2 for an invalid scenario or arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from swarm.app import REPO_ROOT
from swarm.app import scenario as scenario_mod
from swarm.app.evaluation import reference_sets
from swarm.app.scenario import ProcessPlan, Scenario, ScenarioError
from swarm.wire.session import StopSignal

log = logging.getLogger(__name__)

POLL = 0.05  # seconds between checks of the run's state
KILL_WAIT = 5.0  # seconds to wait after SIGKILL (and after SIGTERM, at most)
PRESENCE_TIMEOUT = 5.0  # waiting for the services' tokens after their ready lines


# --------------------------------------------------------------------------------------
# Output


class LineSink:
    """Writes ``name | line`` to a stream, one whole line at a time, from any thread."""

    def __init__(self, stream: IO[str], width: int):
        self.stream = stream
        self.width = width
        self._lock = threading.Lock()
        self._broken = False

    def write(self, name: str, line: str) -> None:
        text = f"{name:<{self.width}} | {line.rstrip(chr(10)).rstrip(chr(13))}\n"
        with self._lock:
            if self._broken:
                return
            try:
                self.stream.write(text)
                self.stream.flush()
            except (BrokenPipeError, ValueError, OSError):
                self._broken = True  # keep draining the children, print nothing more


# --------------------------------------------------------------------------------------
# One supervised process


class Child:
    """A started process: its output is read, prefixed and matched line by line."""

    def __init__(self, plan: ProcessPlan, sink: LineSink, env: dict[str, str]):
        self.plan = plan
        self.sink = sink
        self.ready = threading.Event()
        self.done = threading.Event()
        self.done_at: float | None = None
        self.eof = threading.Event()
        self.stop_requested = False
        self.signals_sent: list[str] = []
        self.exited_early = False
        self.finished = False  # a oneshot that exited 0 (and was logged)
        self._ready_re = re.compile(plan.ready) if plan.ready else None
        self._done_re = re.compile(plan.done) if plan.done else None
        self.started_at = time.monotonic()
        self.ready_at: float | None = None
        self.popen = subprocess.Popen(
            plan.argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            errors="replace",
            bufsize=1,
            start_new_session=True,
        )
        if self._ready_re is None:
            self._mark_ready()
        self._reader = threading.Thread(target=self._read, name=f"out {plan.name}", daemon=True)
        self._reader.start()
        log.debug("started %s (pid %d): %s", plan.name, self.popen.pid, " ".join(plan.argv))

    @property
    def name(self) -> str:
        return self.plan.name

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def _mark_ready(self) -> None:
        if not self.ready.is_set():
            self.ready_at = time.monotonic()
            self.ready.set()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        try:
            for line in self.popen.stdout:
                self.sink.write(self.name, line)
                if self._ready_re is not None and not self.ready.is_set():
                    if self._ready_re.search(line):
                        self._mark_ready()
                if self._done_re is not None and not self.done.is_set():
                    if self._done_re.search(line):
                        self.done_at = time.monotonic()
                        self.done.set()
        except (OSError, ValueError) as exc:
            log.debug("reading %s: %s", self.name, exc)
        finally:
            self.eof.set()

    def send(self, sig: signal.Signals) -> None:
        """Signal the process's group (its own session: the process and its children)."""
        if self.popen.poll() is not None:
            return
        self.signals_sent.append(sig.name)
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def join_output(self, timeout: float = 2.0) -> None:
        self._reader.join(timeout)


# --------------------------------------------------------------------------------------
# The launcher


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
    """Runs one scenario; ``run()`` returns a RunResult. See the module docstring."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        duration: float | None = None,
        out: IO[str] | None = None,
        python: str = sys.executable,
        scenario_file: str | None = None,
        figure: Path | None = None,
    ):
        self.scenario = scenario
        self.figure = figure
        self.duration = scenario.duration if duration is None else duration
        self.python = python
        self.scenario_file = scenario_file
        self._tmp = Path(tempfile.mkdtemp(prefix="swarm-up-"))
        self.stats_file = self._tmp / "fusion_stats.json"
        self.plans = scenario_mod.plan(scenario, python=python, stats_file=self.stats_file)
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
            for child in self.children:
                child.send(signal.SIGKILL)
            for child in self.children:
                try:
                    child.popen.wait(KILL_WAIT)
                except subprocess.TimeoutExpired:
                    pass
            ended_by = "interrupted twice"
            self._close_monitor()
        finally:
            for child in self.children:  # whatever happened, leave nothing behind
                if child.poll() is None:
                    child.send(signal.SIGKILL)
                    try:
                        child.popen.wait(KILL_WAIT)
                    except subprocess.TimeoutExpired:
                        log.error("%s (pid %d) survived SIGKILL", child.name, child.pid)
        stopped = time.monotonic()
        self._judge(ended_by)
        summary = self._summary(ended_by, stopped - started, run_started, stopped)
        exit_code = 0 if all(o.failure is None for o in self.outcomes) else 1
        if ended_by.startswith("startup failed") or ended_by == "interrupted twice":
            exit_code = 1
        summary["exit_code"] = exit_code
        shutil.rmtree(self._tmp, ignore_errors=True)
        return RunResult(exit_code, summary, self.outcomes)

    # ------------------------------------------------------------------ start

    def _env(self, plan: ProcessPlan) -> dict[str, str]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **plan.env}
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p
        )
        return env

    def _start(self, outcome: Outcome) -> Child:
        plan = outcome.plan
        try:
            child = Child(plan, self.sink, self._env(plan))
        except OSError as exc:
            outcome.failure = f"could not start: {exc}"
            raise StartupFailure(f"{plan.name} could not start: {exc}") from None
        outcome.child = child
        self.children.append(child)
        return child

    def _start_all(self) -> None:
        stages = (scenario_mod.STAGE_ROUTER, scenario_mod.STAGE_SERVICES, scenario_mod.STAGE_WORLD)
        for stage in stages:
            batch = [o for o in self.outcomes if o.plan.stage == stage]
            if batch:
                log.info("starting %s", ", ".join(o.plan.name for o in batch))
            children = [self._start(o) for o in batch]
            self._wait_ready(children)
            if stage == scenario_mod.STAGE_ROUTER:
                self._open_monitor()
            elif stage == scenario_mod.STAGE_SERVICES:
                self._wait_presence(children)

    def _wait_ready(self, children: Sequence[Child]) -> None:
        deadline = time.monotonic() + self.scenario.ready_timeout
        stopper = self._stopper
        assert stopper is not None
        while True:
            self._check_alive(during_startup=True)
            waiting = [c for c in children if not c.ready.is_set() and c.poll() is None]
            if not waiting:
                return
            if stopper.is_set():
                raise StartupInterrupted()
            if time.monotonic() >= deadline:
                names = ", ".join(c.name for c in waiting)
                for c in waiting:
                    self._outcome(c).failure = (
                        f"not ready within {self.scenario.ready_timeout:g} s "
                        f"(no line matching {c.plan.ready!r})"
                    )
                raise StartupFailure(f"not ready within {self.scenario.ready_timeout:g} s: {names}")
            stopper.wait(POLL)

    def _open_monitor(self) -> None:
        s = self.scenario
        if s.world is None and s.estimator is None and s.fusion is None and not s.wait_for:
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
        world = next((c for c in self.children if c.plan.role == "world"), None)
        has_fusion = any(c.plan.role == "fusion" for c in self.children)
        expected_t = self.scenario.last_observed_t()
        others = [c for c in self.children if c.plan.role != "router"]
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
            assert self.scenario.world is not None
            if last.t >= expected_t - 1e-6 * self.scenario.world.dt:
                log.info("fusion published sets for the last step (t=%g)", last.t)
                return True
        quiet_since = max(world.done_at, recorder.last_sets_monotonic or 0.0)
        if now - quiet_since >= settle:
            log.info("fusion quiet for %g s after the world was done", settle)
            return True
        return False

    # ------------------------------------------------------------------ stop

    def _stop_all(self) -> None:
        clients = [c for c in self.children if c.plan.role != "router"]
        routers = [c for c in self.children if c.plan.role == "router"]
        self._stop_group(list(reversed(clients)))
        self._close_monitor()
        self._stop_group(routers)
        for child in self.children:
            child.join_output()

    def _stop_group(self, children: Sequence[Child]) -> None:
        for child in children:
            child.stop_requested = True
        escalation = (
            (signal.SIGINT, self.scenario.stop_grace),
            (signal.SIGTERM, min(KILL_WAIT, self.scenario.stop_grace)),
            (signal.SIGKILL, KILL_WAIT),
        )
        for sig, wait in escalation:
            running = [c for c in children if c.poll() is None]
            if not running:
                return
            if sig != signal.SIGINT:
                log.warning(
                    "%s still running: sending %s", ", ".join(c.name for c in running), sig.name
                )
            for child in running:
                child.send(sig)
            deadline = time.monotonic() + wait
            while any(c.poll() is None for c in running) and time.monotonic() < deadline:
                time.sleep(POLL)  # not interruptible on purpose: we are stopping already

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

    def _judge(self, ended_by: str) -> None:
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

    def _summary(
        self, ended_by: str, wall_s: float, run_started: float | None, stopped: float
    ) -> dict[str, Any]:
        s = self.scenario
        summary: dict[str, Any] = {
            "scenario": s.name,
            "file": self.scenario_file,
            "router": s.router_endpoint,
            "duration_s": round(wall_s, 3),
            "run_s": None if run_started is None else round(stopped - run_started, 3),
            "ended_by": ended_by,
            "processes": [o.to_dict() for o in self.outcomes],
            "fusion": None,
        }
        recorder = self.monitor.recorder if self.monitor is not None else None
        missions = recorder.missions() if recorder is not None else {}
        if s.estimator is not None or s.fusion is not None:
            summary["fusion"] = self._fusion_summary(sets_figure=self._sets_figure(missions))
        if missions:
            summary["boats"] = {boat: m.summary() for boat, m in missions.items()}
            if self.figure is not None and recorder is not None:
                self._missions_figure(recorder, missions)
        return summary

    def _sets_figure(self, missions: Mapping[str, Any]) -> Path | None:
        """Where the fusion's figure goes: ``--figure``, or beside it when the boats' figure
        takes that name (``F.png`` -> ``F_sets.png``)."""
        if self.figure is None or not missions:
            return self.figure
        return self.figure.with_name(f"{self.figure.stem}_sets{self.figure.suffix}")

    def _missions_figure(self, recorder: Any, missions: Mapping[str, Any]) -> None:
        """Fig. 9-like: the fused sets at the reference time under the boats' tracks."""
        from planner.figures import BoatPath, draw_missions
        from robots.flows import SingleGyre

        assert self.figure is not None
        reference = reference_sets(recorder)
        if reference is None:
            log.warning("no sets or truth recorded: no figure of the missions")
            return
        boats = [
            BoatPath(
                m.planner,
                f"boat {boat}, {m.planner}: {m.state} (E={m.effort:.3f}, {m.time_s:.0f} s)",
                m.track,
                m.waypoints,
            )
            for boat, m in missions.items()
        ]
        first = next(iter(missions.values()))
        try:
            self.figure.parent.mkdir(parents=True, exist_ok=True)
            draw_missions(
                self.figure,
                bounds=SingleGyre().bounds,
                sets_xy=reference[0],
                sets_labels=reference[1],
                boats=boats,
                start=first.start,
                goal=first.goal,
                title="Tank: fused coherent sets (noisy model) and the boats in the true flow",
            )
            log.info("wrote %s", self.figure)
        except Exception:  # a failed figure must not lose the summary
            log.exception("drawing the missions figure failed")

    def _fusion_summary(self, sets_figure: Path | None) -> dict[str, Any] | None:
        from swarm.app.evaluation import Recorder, fusion_summary

        stats = None
        try:
            stats = json.loads(self.stats_file.read_text(encoding="utf-8"))
            if not isinstance(stats, dict):
                log.warning("fusion stats file holds %s, not an object", type(stats).__name__)
                stats = None
        except FileNotFoundError:
            log.warning("the fusion wrote no stats file")
        except (OSError, ValueError) as exc:
            log.warning("cannot read the fusion's stats file: %s", exc)
        recorder = self.monitor.recorder if self.monitor is not None else Recorder()
        estimator = self.scenario.estimator or scenario_mod.EstimatorSpec()
        fusion = self.scenario.fusion or scenario_mod.FusionSpec()
        try:
            return fusion_summary(
                recorder, estimator.estimator_params(), fusion.min_observed, stats, sets_figure
            )
        except Exception:  # a failed evaluation must not lose the rest of the summary
            log.exception("evaluating the fusion failed")
            return {"updates_published": None, "ari_vs_offline_truth": None, "stats": stats}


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


# --------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", type=Path, metavar="SCENARIO.toml", help="scenario file")
    parser.add_argument(
        "--duration",
        type=_positive_float,
        metavar="SECONDS",
        help="run at most this long once every process is ready (default: the scenario's)",
    )
    parser.add_argument(
        "--summary", type=Path, metavar="FILE.json", help="write the run's summary here"
    )
    parser.add_argument(
        "--figure",
        type=Path,
        metavar="FILE.png",
        help="draw the fusion's final sets beside the offline truth",
    )
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="run the router on this endpoint instead of the scenario's (e.g. a free port)",
    )
    parser.add_argument(
        "--certs",
        type=Path,
        metavar="DIR",
        help="a secure scenario's certificates are in DIR (made by swarm certs DIR --scenario "
        "FILE) instead of the directory its [security] table names",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="print each process's command line and exit"
    )


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def load_scenario(path: Path, router: str | None = None) -> Scenario:
    """Load a scenario file, optionally moved to another router endpoint."""
    scenario = scenario_mod.load(path)
    return scenario if router is None else scenario.with_router(router)


def run(args: argparse.Namespace, *, stop: threading.Event | None = None) -> int:
    try:
        scenario = load_scenario(args.scenario, args.router)
        if getattr(args, "certs", None) is not None:
            scenario = scenario.with_certs(args.certs)
    except ScenarioError as exc:
        log.error("%s: %s", args.scenario, exc)
        return 2
    except OSError as exc:
        log.error("cannot read scenario %s: %s", args.scenario, exc)
        return 2
    if args.dry_run:
        for p in scenario_mod.plan(scenario, stats_file="FUSION_STATS.json"):
            sys.stdout.write(f"{p.name}: {_shell_join(p.argv)}\n")
        sys.stdout.flush()
        return 0
    if scenario.security is not None:
        # A secure scenario's certificates: the CA and any missing one are made here
        # (existing valid ones are kept), so `swarm up deploy/secure.toml` just works.
        from swarm.app import certs, certs_cli

        try:
            report = certs_cli.ensure_for_scenario(scenario)
        except (certs.CertError, OSError) as exc:
            log.error("%s: certificates: %s", args.scenario, exc)
            return 2
        if report.created:
            log.info("made %d certificate(s) in %s", len(report.created), report.directory)
    launcher = Launcher(
        scenario, duration=args.duration, scenario_file=str(args.scenario), figure=args.figure
    )
    result = launcher.run(stop=stop)
    text = json.dumps(result.summary, indent=2, default=_json_default)
    log.info("summary:\n%s", text)
    if args.summary is not None:
        try:
            args.summary.parent.mkdir(parents=True, exist_ok=True)
            args.summary.write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            log.error("cannot write the summary to %s: %s", args.summary, exc)
            return 1
    failed = [o.plan.name for o in result.outcomes if o.failure]
    if result.exit_code:
        log.error("scenario %s failed (%s)", scenario.name, ", ".join(failed) or "startup")
    else:
        log.info("scenario %s: every process exited cleanly", scenario.name)
    return result.exit_code


def _shell_join(argv: Sequence[str]) -> str:
    import shlex

    return " ".join(shlex.quote(a) for a in argv)


def _json_default(value: object) -> object:
    to_list: Callable[[], object] | None = getattr(value, "tolist", None)
    if callable(to_list):
        return to_list()
    return str(value)
