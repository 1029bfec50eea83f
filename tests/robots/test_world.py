"""The simulated world without zenoh: layouts, stepping, the truth it publishes, and the
plumbing (one-slot mailbox, rejection counter) the sensor processes share."""

from __future__ import annotations

import argparse
import logging
import threading

import numpy as np
import pytest

from robots import flows
from robots.flows import FLOW_NAMES, make_flow, paper_count
from robots.world import (
    World,
    WorldSettings,
    WorldState,
    add_arguments,
    advance,
    grid_shape,
    initial_state,
    run,
    truth_message,
)
from swarm.wire import schemas
from swarm.wire.mailbox import LatestPayload


def settings(**changes) -> WorldSettings:
    values = dict(
        world_id="world",
        flow="double_gyre",
        particles=50,
        layout="uniform",
        seed=3,
        dt=0.1,
        rate=20.0,
        steps=4,
    )
    values.update(changes)
    return WorldSettings(**values)


@pytest.mark.parametrize(
    ("name", "cls"),
    [
        ("double_gyre", flows.DoubleGyre),
        ("bickley_jet", flows.BickleyJet),
        ("tank", flows.SingleGyre),
    ],
)
def test_make_flow_knows_the_cli_names(name, cls):
    assert isinstance(make_flow(name), cls)
    assert name in FLOW_NAMES


def test_make_flow_refuses_an_unknown_name():
    with pytest.raises(ValueError, match="unknown flow 'ocean'"):
        make_flow("ocean")


def test_uniform_layout_is_reproducible_and_inside_the_domain():
    flow = flows.DoubleGyre()
    a = initial_state(flow, 300, "uniform", np.random.default_rng(7))
    b = initial_state(flow, 300, "uniform", np.random.default_rng(7))
    c = initial_state(flow, 300, "uniform", np.random.default_rng(8))
    assert (a.step, a.t, a.n) == (0, 0.0, 300)
    np.testing.assert_array_equal(a.ids, np.arange(300))
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(a.positions, c.positions)
    assert a.positions[:, 0].min() >= 0 and a.positions[:, 0].max() <= 2
    assert a.positions[:, 1].min() >= 0 and a.positions[:, 1].max() <= 1


def test_grid_layout_has_square_cells_and_about_n_particles():
    assert grid_shape(flows.DoubleGyre(), 200) == (20, 10)
    state = initial_state(flows.DoubleGyre(), 200, "grid", np.random.default_rng(0))
    assert state.n == 200
    nx, ny = grid_shape(flows.BickleyJet(), 1000)
    assert abs(nx * ny - 1000) <= max(nx, ny)
    assert grid_shape(flows.DoubleGyre(), 1) == (1, 1)


def test_paper_layout_has_the_papers_count_and_refuses_another():
    flow = flows.SingleGyre()
    state = initial_state(flow, None, "paper", np.random.default_rng(0))
    assert state.n == paper_count(flow) == flows.TANK_PARTICLES
    with pytest.raises(ValueError, match="has 3591 particles"):
        initial_state(flow, 100, "paper", np.random.default_rng(0))
    assert paper_count(flows.BickleyJet()) == 9900
    assert paper_count(flows.DoubleGyre()) == 20_000


@pytest.mark.parametrize("layout", ["uniform", "grid"])
def test_uniform_and_grid_layouts_need_a_count(layout):
    with pytest.raises(ValueError, match="needs a number of particles"):
        initial_state(flows.DoubleGyre(), None, layout, np.random.default_rng(0))


def test_state_arrays_are_read_only():
    state = initial_state(flows.DoubleGyre(), 10, "uniform", np.random.default_rng(0))
    with pytest.raises(ValueError, match="read-only"):
        state.positions[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        state.ids[0] = 5


def test_state_refuses_mismatched_ids():
    with pytest.raises(ValueError, match=r"ids must have shape \(2,\)"):
        WorldState(0, 0.0, np.arange(3), np.zeros((2, 2)))


def test_advance_is_one_wrapped_rk4_step_and_keeps_t_equal_to_step_dt():
    flow = flows.BickleyJet()
    state = initial_state(flow, 100, "uniform", np.random.default_rng(1))
    first = advance(state, flow, 0.1)
    np.testing.assert_array_equal(first.positions, flows.step(flow, state.positions, 0.0, 0.1))
    for _ in range(29):
        first = advance(first, flow, 0.1)
    assert first.step == 30
    assert first.t == 30 * 0.1  # exactly: computed from the step, not accumulated
    assert first.positions[:, 0].min() >= 0 and first.positions[:, 0].max() < flow.x_period
    np.testing.assert_array_equal(first.ids, state.ids)


def test_the_world_converges_to_the_reference_integrator_at_fourth_order():
    """40 steps of 0.1 through the double gyre: within 1e-2 of RK45 everywhere (this flow
    is chaotic near its separatrix), and halving dt cuts the error ~16x (RK4)."""
    flow = flows.DoubleGyre()
    start = initial_state(flow, 200, "grid", np.random.default_rng(0))
    reference = flows.advect(flow, start.positions, [0.0, 4.0], rtol=1e-10, atol=1e-12)[-1]
    errors = []
    for dt, steps in ((0.1, 40), (0.05, 80)):
        state = start
        for _ in range(steps):
            state = advance(state, flow, dt)
        assert state.t == pytest.approx(4.0, abs=1e-12)
        errors.append(np.abs(state.positions - reference).max())
    assert errors[0] < 1e-2
    assert errors[1] < errors[0] / 10


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan"), float("inf")])
def test_advance_refuses_a_bad_dt(dt):
    flow = flows.DoubleGyre()
    state = initial_state(flow, 3, "uniform", np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt must be a positive number"):
        advance(state, flow, dt)


def test_truth_message_round_trips():
    state = initial_state(flows.DoubleGyre(), 20, "uniform", np.random.default_rng(0))
    truth = truth_message(advance(state, flows.DoubleGyre(), 0.25))
    decoded = schemas.WorldTruth.from_bytes(truth.to_bytes())
    assert (decoded.step, decoded.t) == (1, 0.25)
    np.testing.assert_array_equal(decoded.positions, truth.positions)
    np.testing.assert_array_equal(decoded.ids, np.arange(20))


def test_world_gives_steps_zero_to_k_then_nothing():
    world = World(settings(steps=3, dt=0.5))
    truths = []
    while (truth := world.next_truth()) is not None:
        truths.append(truth)
    assert [(m.step, m.t) for m in truths] == [(0, 0.0), (1, 0.5), (2, 1.0), (3, 1.5)]
    assert world.done
    assert world.next_truth() is None


def test_world_is_reproducible_from_its_seed():
    a, b = World(settings(seed=11)), World(settings(seed=11))
    for _ in range(3):
        assert a.next_truth() == b.next_truth()
    assert World(settings(seed=12)).next_truth() != World(settings(seed=11)).next_truth()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"world_id": "a/b"}, "forbidden"),
        ({"flow": "ocean"}, "unknown flow"),
        ({"layout": "spiral"}, "unknown layout"),
        ({"particles": 0}, "--particles must be positive"),
        ({"dt": 0.0}, "--dt must be a positive"),
        ({"rate": -1.0}, "--rate must be a positive"),
        ({"steps": -1}, "--steps must be non-negative"),
    ],
    ids=["id", "flow", "layout", "particles", "dt", "rate", "steps"],
)
def test_settings_are_checked(changes, message):
    with pytest.raises(ValueError, match=message):
        settings(**changes)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_run_refuses_bad_settings_with_exit_2_before_any_session(caplog):
    args = parse(
        "--flow", "tank", "--layout", "paper", "--particles", "5",
        "--dt", "0.1", "--rate", "10", "--steps", "3",
    )  # fmt: skip
    with caplog.at_level(logging.ERROR):
        assert run(args) == 2
    assert "has 3591 particles" in caplog.text
    args = parse("--flow", "tank", "--dt", "0.1", "--rate", "10", "--steps", "3")
    assert run(args) == 2  # uniform without --particles
    assert "needs a number of particles" in caplog.text


def test_cli_defaults():
    args = parse(
        "--flow", "double_gyre", "--particles", "9", "--dt", "0.1", "--rate", "5", "--steps", "1"
    )
    assert (args.id, args.layout, args.seed) == ("world", "uniform", 0)


def test_latest_payload_keeps_only_the_newest():
    box = LatestPayload()
    assert box.take(0.0) is None
    for payload in (b"1", b"2", b"3"):
        box.put(payload)
    assert box.take(0.0) == b"3"
    assert box.take(0.0) is None
    assert (box.received, box.superseded) == (3, 2)


def test_latest_payload_wakes_a_waiting_taker():
    box = LatestPayload()
    got: list[bytes | None] = []
    taker = threading.Thread(target=lambda: got.append(box.take(10.0)))
    taker.start()
    box.put(b"x")
    taker.join(10.0)
    assert got == [b"x"]
