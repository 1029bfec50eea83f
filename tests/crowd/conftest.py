"""Shared by the crowd tests: the real hotel sequence, shipped in data/eth_biwi/hotel
(synthetic ones: synthetic.py)."""

from __future__ import annotations

import numpy as np
import pytest
from support import REPO_ROOT

HOTEL_DIR = REPO_ROOT / "data" / "eth_biwi" / "hotel"


@pytest.fixture(scope="session")
def hotel_dir():
    assert (HOTEL_DIR / "obsmat.txt").is_file(), f"the hotel sequence is missing: {HOTEL_DIR}"
    return HOTEL_DIR


@pytest.fixture(scope="session")
def hotel(hotel_dir):
    from swarm.wire.tracks import load_tracks

    return load_tracks(hotel_dir)


@pytest.fixture(scope="session")
def hotel_table(hotel_dir) -> np.ndarray:
    """The raw obsmat table, read independently of the loader (numpy's own parser)."""
    return np.loadtxt(hotel_dir / "obsmat.txt")
