"""The set count: the spectral criterion, its hysteresis, and n_sets="auto" in the
estimator (labels below the count, state that round-trips mid-streak)."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.clustering import cluster_eigenfunctions
from estimator.online import OnlineCoherentSets
from estimator.set_count import HeldCount, held_count, level_gaps, spectral_count
from robots.flows import MixedCells, advect, uniform_particles

DOUBLE_GYRE_LIKE = np.array([1.0, 0.956, 0.75, 0.29, 0.21, 0.19, 0.16, 0.14, 0.11, 0.10, 0.085])
# Centred (no constant function): a large gap after the jet's split (2 with the constant)
# and another after 9, as on the Bickley jet.
BICKLEY_LIKE = np.array([0.99, 0.84, 0.74, 0.73, 0.72, 0.70, 0.68, 0.66, 0.52, 0.49, 0.45])


def test_the_count_is_before_the_gap():
    assert spectral_count(DOUBLE_GYRE_LIKE, 10, centred=False) == 3


def test_the_finest_level_as_clear_as_half_the_largest_gap_wins():
    assert spectral_count(BICKLEY_LIKE, 10, centred=True) == 9
    # The same spectrum read as uncentred has no constant: the levels shift by one.
    assert spectral_count(BICKLEY_LIKE, 10, centred=False) == 8
    # A second gap under half the largest is not a level.
    spectrum = np.array([1.0, 0.95, 0.5, 0.4, 0.3, 0.25, 0.2])
    assert spectral_count(spectrum, 5, centred=False) == 2
    assert spectral_count(spectrum, 5, centred=False, gap_fraction=0.2) == 4


def test_max_sets_bounds_the_count():
    cells = np.array([1.0, 0.96, 0.9, 0.85, 0.8, 0.2, 0.1])
    assert spectral_count(cells, 6, centred=False) == 5
    # Below the bound the gap after 5 is not seen: no level stands out, the finest is taken.
    assert spectral_count(cells, 4, centred=False) == 4


def test_a_flat_spectrum_gives_the_coarsest_split():
    assert spectral_count(np.ones(11), 10, centred=False) == 2


def test_too_few_eigenvalues_or_sets_are_refused():
    with pytest.raises(ValueError, match="need 11"):
        level_gaps(np.ones(10), 10)
    with pytest.raises(ValueError, match="max_sets must be at least 2"):
        spectral_count(np.ones(5), 1, centred=False)
    with pytest.raises(ValueError, match="finite"):
        spectral_count(np.array([1.0, np.nan, 0.5]), 2, centred=False)


def test_the_count_moves_only_after_patience_wins_in_a_row():
    state = held_count(None, 4, patience=3)
    assert state.current == 4  # the first proposal is taken at once
    for proposal, expected in [(3, 4), (3, 4), (4, 4), (3, 4), (3, 4), (3, 3), (3, 3)]:
        state = held_count(state, proposal, patience=3)
        assert state.current == expected


def test_alternating_proposals_never_flicker_the_count():
    state = held_count(None, 3, patience=2)
    counts = []
    for proposal in [4, 5] * 20 + [4, 3] * 20:
        state = held_count(state, proposal, patience=2)
        counts.append(state.current)
    assert set(counts) == {3}


def test_held_count_state_is_checked():
    assert HeldCount.from_list([3, 4, 1], 10) == HeldCount(3, 4, 1)
    for bad in ([1, 3, 0], [3, 11, 0], [3, 3, -1], ["x", 3, 0], [3, 3]):
        with pytest.raises(ValueError, match="set count"):
            HeldCount.from_list(bad, 10)


# ------------------------------------------------------------------ in the estimator

CELLS = dict(sigma=0.75, eps=1e-5, n_features=100, random_state=0)


@pytest.fixture(scope="module")
def three_cells():
    """600 particles in 3 sealed, stirred cells, t = 0 .. 20 every 0.5."""
    flow = MixedCells(cells=3)
    x0 = uniform_particles(flow, 600, np.random.default_rng(3))
    trajectory = advect(flow, x0, np.arange(0.0, 20.01, 0.5))
    trajectory.flags.writeable = False
    return trajectory


def test_auto_finds_three_cells_and_labels_stay_below_the_count(three_cells):
    est = OnlineCoherentSets("auto", max_sets=8, **CELLS)
    counts = []
    for snapshot in three_cells:
        est.partial_fit(snapshot)
        if hasattr(est, "labels_"):
            counts.append(est.n_sets_)
            assert est.labels_.min() >= 0 and est.labels_.max() < est.n_sets_
            assert est.cluster_centers_.shape == (est.n_sets_, est.n_sets_)
            assert est.eigenvalues_.shape == (9,)
            assert est.predict(three_cells[0][:50]).max() < est.n_sets_
    assert counts[len(counts) // 2 :] == [3] * (len(counts) - len(counts) // 2)
    # Each cell is one set: particles of a cell share a label.
    cell = np.floor(three_cells[0][:, 0]).astype(int)
    for c in range(3):
        assert np.bincount(est.labels_[cell == c]).max() >= 0.95 * (cell == c).sum()
    # The count did change on the way (it starts where nothing has dispersed yet).
    assert counts[0] != 3


def test_a_fixed_count_is_its_own_n_sets_(three_cells):
    est = OnlineCoherentSets(4, **CELLS).fit(three_cells[:6])
    assert est.n_sets_ == 4 and est.proposed_n_sets_ == 4 and est.eigenvalues_.shape == (4,)


def test_state_round_trips_in_the_middle_of_a_streak(three_cells):
    whole = OnlineCoherentSets("auto", max_sets=8, count_patience=4, **CELLS)
    part = OnlineCoherentSets("auto", max_sets=8, count_patience=4, **CELLS)
    cut = None
    for i, snapshot in enumerate(three_cells):
        whole.partial_fit(snapshot)
        part.partial_fit(snapshot)
        if i and part._count.streak > 0:  # a new count is being proposed, not yet taken
            cut = i
            break
    assert cut is not None, "no streak to cut in"
    resumed = OnlineCoherentSets.from_state(part.get_state())
    assert resumed._count == part._count
    for snapshot in three_cells[cut + 1 :]:
        whole.partial_fit(snapshot)
        resumed.partial_fit(snapshot)
        assert resumed.n_sets_ == whole.n_sets_
        np.testing.assert_array_equal(resumed.labels_, whole.labels_)


def test_a_state_whose_count_disagrees_is_refused(three_cells):
    est = OnlineCoherentSets("auto", max_sets=8, **CELLS).fit(three_cells[:10])
    state = est.get_state()
    state["set_count"] = [est.n_sets_ % 8 + 2, est.n_sets_ % 8 + 2, 0]
    with pytest.raises(ValueError, match="set count"):
        OnlineCoherentSets.from_state(state)


@pytest.mark.parametrize(
    "params, message",
    [
        (dict(n_sets="three"), 'positive integer or "auto"'),
        (dict(n_sets="auto", max_sets=1), "max_sets must be at least 2"),
        (dict(n_sets="auto", n_eigenvectors=4), "n_eigenvectors must be left unset"),
        (dict(n_sets="auto", count_patience=0), "count_patience"),
        (dict(n_sets="auto", max_sets=100), "exceeds n_features"),
    ],
    ids=["word", "max-sets-1", "n-eigenvectors", "patience-0", "max-sets-over-features"],
)
def test_bad_count_parameters_are_named(three_cells, params, message):
    with pytest.raises(ValueError, match=message):
        OnlineCoherentSets(**{**CELLS, **params}).partial_fit(three_cells[0])


def test_a_changed_count_keeps_numbers_below_it_and_follows_the_old_sets():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 4, 400)
    corners = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]])
    four = cluster_eigenfunctions(corners[truth] + rng.normal(0, 0.3, (400, 2)), 4, rng)
    merged = np.minimum(truth, 2)  # the last two sets become one
    three_centres = np.array([[0.0, 0.0], [5.0, 0.0], [2.5, 5.0]])
    values = three_centres[merged] + rng.normal(0, 0.3, (400, 2))
    three = cluster_eigenfunctions(values, 3, rng, previous=four.labels, previous_sets=4)
    assert three.labels.max() < 3
    for t in (0, 1):  # the sets that did not change keep their numbers where they can
        old = np.bincount(four.labels[truth == t]).argmax()
        new = np.bincount(three.labels[truth == t]).argmax()
        if old < 3:
            assert new == old
    back = cluster_eigenfunctions(
        corners[truth] + rng.normal(0, 0.3, (400, 2)),
        4,
        rng,
        previous=three.labels,
        previous_sets=3,
    )
    assert back.labels.max() < 4
    for t in (0, 1):
        assert (
            np.bincount(back.labels[truth == t]).argmax()
            == np.bincount(three.labels[truth == t]).argmax()
        )


def test_the_sets_message_carries_the_count_in_force(three_cells):
    from estimator.assembly import Snapshot
    from estimator.fuser import Fuser
    from swarm.wire.schemas import CoherentSets

    fuser = Fuser(OnlineCoherentSets("auto", max_sets=8, **CELLS))
    ids = np.arange(three_cells.shape[1], dtype=np.int64)
    counts = []
    for i, positions in enumerate(three_cells):
        snapshot = Snapshot(
            t=0.5 * i, ids=ids, positions=positions, n_observed=ids.size, source_stamps={},
            reference=i == 0, index=i, generation=0, released_by="window",
        )  # fmt: skip
        sets = fuser.fuse(snapshot)
        if sets is None:
            continue
        assert sets.n_sets == fuser.estimator.n_sets_
        assert sets.labels.max() < sets.n_sets
        assert CoherentSets.from_bytes(sets.to_bytes()).n_sets == sets.n_sets
        counts.append(sets.n_sets)
    assert len(set(counts)) > 1 and counts[-1] == 3  # the count changed, and the message too
