"""A user's own recorded flow, replayed to the real `swarm fusion`: a ``t,id,x,y`` CSV
written from a double-gyre run, sent by the real `swarm replay` through a real router,
gives the same coherent sets live as the estimator gives offline on the file."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from support import DEFAULT_TIMEOUT, pick_free_port, run_scenario, swarm_command, tcp_endpoint

from estimator import OnlineCoherentSets
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire import keys, schemas
from swarm.wire.tracks import load_tracks, tracks_from_arrays, write_csv

pytestmark = pytest.mark.integration

STARTUP_TIMEOUT = 30.0  # a fusion process imports numpy, scipy, sklearn and zenoh
# The estimator `swarm fusion` builds with its defaults (and --seed 0).
ESTIMATOR = {"n_sets": 3, "sigma": 0.75, "eps": 1e-5, "n_features": 100, "random_state": 0}
TIMES = np.arange(31) * 0.5


@pytest.fixture(scope="module")
def gyre_csv(tmp_path_factory):
    """150 double-gyre particles at t = 0, 0.5, ..., 15 s, as a user's CSV; and the
    trajectory (T, n, 2) the estimator fits offline."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 150, np.random.default_rng(11))
    trajectory = advect(flow, x0, TIMES)
    n = x0.shape[0]
    tracks = tracks_from_arrays(
        "gyre",
        np.repeat(TIMES, n),
        np.tile(np.arange(n), TIMES.size),
        trajectory.reshape(-1, 2),
        dt=0.5,
    )
    path = tmp_path_factory.mktemp("recording") / "gyre.csv"
    write_csv(tracks, path)
    return path, trajectory


def offline_sets(path):
    """The estimator on the file as read back: every instant, in time order."""
    recording = load_tracks(path)
    estimator = OnlineCoherentSets(**ESTIMATOR)
    for _, _, positions in recording.snapshots():  # rows of a time are in id order
        estimator.partial_fit(positions)
    return recording, estimator


def test_a_recorded_csv_replayed_to_the_fusion_gives_the_offline_sets(
    router, start_process, open_client, gyre_csv
):
    path, trajectory = gyre_csv
    recording, offline = offline_sets(path)
    assert recording.format == "csv" and recording.dt == pytest.approx(0.5)
    np.testing.assert_array_equal(recording.positions[-150:], trajectory[-1])  # exact CSV

    session = open_client(router.endpoint)
    received: queue.Queue = queue.Queue()
    session.declare_subscriber(
        keys.FUSION_SETS_KEY, lambda s: received.put(schemas.CoherentSets.from_bytes(s.payload))
    )
    start_process(
        swarm_command("fusion", "-e", router.endpoint, "--no-shm"),
        ready="fusion ready", timeout=STARTUP_TIMEOUT, name="fusion",
    )  # fmt: skip
    replay = start_process(
        swarm_command(
            "replay", "--data", str(path), "--id", "tank-cam", "--speed", "20",
            "--wait-for", "fusion/fusion", "--linger", "0", "-e", router.endpoint, "--no-shm",
        ),
        ready="observer tank-cam ready", timeout=STARTUP_TIMEOUT, name="replay",
    )  # fmt: skip
    deadline = time.monotonic() + DEFAULT_TIMEOUT
    last = None
    while last is None or last.t < TIMES[-1]:
        left = deadline - time.monotonic()
        assert left > 0, f"no sets for t = {TIMES[-1]}; last: {last and last.t}"
        last = received.get(timeout=left)
    assert replay.wait(DEFAULT_TIMEOUT) == 0, replay.output[-2000:]

    assert last.ids.tolist() == list(range(150)) and last.n_observed == 150
    np.testing.assert_array_equal(last.positions, trajectory[-1])
    np.testing.assert_allclose(last.eigenvalues, offline.eigenvalues_, rtol=1e-9)
    assert adjusted_rand_score(offline.labels_, last.labels) == pytest.approx(1.0)


SCENARIO = """
[scenario]
name = "recorded"
router = "{router}"
duration = 90.0
ready_timeout = 60.0
zenoh_args = ["--no-shm"]

[replay]                  # instead of [world]: the user's recording, beside this file
data = "gyre.csv"
id = "tank-cam"
speed = 20.0

[estimator]
n_sets = 3
"""


def test_a_scenario_names_a_recording_instead_of_a_world(tmp_path, gyre_csv):
    path, _ = gyre_csv
    (tmp_path / "gyre.csv").write_bytes(path.read_bytes())
    scenario = tmp_path / "recorded.toml"
    scenario.write_text(SCENARIO.format(router=tcp_endpoint(pick_free_port())))
    summary = run_scenario(scenario, 150.0)
    assert summary["ended_by"] == "done"
    by_name = {p["name"]: p for p in summary["processes"]}
    assert by_name["observer/tank-cam"]["exit_code"] == 0
    fusion = summary["fusion"]
    # step: snapshots fused, the reference included.
    assert fusion["final_sets"] == {"t": TIMES[-1], "step": TIMES.size, "particles": 150}
    # Scored against the estimator's offline result on the recording itself.
    assert fusion["evaluation"]["truth_steps_recorded"] == TIMES.size
    assert fusion["ari_vs_offline_truth"] == pytest.approx(1.0), fusion["evaluation"]
