"""Shared by the crowd tests: the real hotel sequence (synthetic ones: synthetic.py).

The hotel data lives beside the repository, at ``../shared/data/eth_biwi/hotel`` from its
root (CI has it). The tests that use it fail, with the path, when it is missing: they are
the main tests of the crowd work and must not be skipped silently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
HOTEL_DIR = REPO_ROOT / ".." / "shared" / "data" / "eth_biwi" / "hotel"


@pytest.fixture(scope="session")
def hotel_dir() -> Path:
    if not (HOTEL_DIR / "obsmat.txt").is_file():
        pytest.fail(f"the hotel sequence is missing: expected {HOTEL_DIR.resolve()}/obsmat.txt")
    return HOTEL_DIR


@pytest.fixture(scope="session")
def hotel(hotel_dir):
    from swarm.wire.pedestrians import load_sequence

    return load_sequence(hotel_dir)


@pytest.fixture(scope="session")
def hotel_table(hotel_dir) -> np.ndarray:
    """The raw obsmat table, read independently of the loader (numpy's own parser)."""
    return np.loadtxt(hotel_dir / "obsmat.txt")
