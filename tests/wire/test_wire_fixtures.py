"""Every encoding that crosses a process boundary is byte for byte what it was before the
house was restructured: messages (any msgpack client reads them), MAVLink frames (any
ground station reads them) and checkpoint files (a resumed fusion reads old ones)."""

from __future__ import annotations

import numpy as np
import pytest
from support.wire_examples import GROUPS, HERE, read_fixture


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_encodings_are_the_fixtures(group):
    expected = read_fixture(group)
    built = GROUPS[group]()
    assert sorted(built) == sorted(expected)
    for name, data in built.items():
        assert data == expected[name], f"{group}/{name} encodes differently"


def test_a_checkpoint_written_before_the_move_loads_and_encodes_the_same():
    from estimator.checkpoint import decode, encode

    data = (HERE / "checkpoint_v1.bin").read_bytes()
    checkpoint = decode(data, "checkpoint_v1.bin")
    assert encode(checkpoint) == data
    estimator = checkpoint.build_estimator("checkpoint_v1.bin")
    assert estimator.n_snapshots_ == 3
    np.testing.assert_array_equal(estimator.labels_, checkpoint.estimator["fitted"]["labels"])
    assert checkpoint.latest is not None and checkpoint.latest.step == 40
