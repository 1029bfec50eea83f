"""One colour per coherent set, the same in every figure and in the live view.

Set k is drawn in ``SET_COLOURS[k % len(SET_COLOURS)]`` everywhere: matplotlib figures take
the hex strings, viewers that want bytes take ``set_rgb``. Particles without a set (label
-1: not yet labelled, or filtered out) are grey. The palette is matplotlib's tab10 order,
the de-facto default of scientific plots, written out so the live view (no matplotlib) and
the figures cannot drift apart.
"""

from __future__ import annotations

import numpy as np

SET_COLOURS: tuple[str, ...] = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
UNLABELLED = "#b0b0b0"


def set_colour(label: int) -> str:
    """The hex colour of coherent set ``label`` (grey for a negative label)."""
    return UNLABELLED if label < 0 else SET_COLOURS[label % len(SET_COLOURS)]


def _rgb(hex_colour: str) -> tuple[int, int, int]:
    return (int(hex_colour[1:3], 16), int(hex_colour[3:5], 16), int(hex_colour[5:7], 16))


_SET_RGB = np.array([_rgb(c) for c in SET_COLOURS], dtype=np.uint8)
_UNLABELLED_RGB = np.array(_rgb(UNLABELLED), dtype=np.uint8)


def set_rgb(labels: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 colours of an array of set labels, grey where a label is negative."""
    labels = np.asarray(labels, dtype=np.int64)
    out = _SET_RGB[np.mod(labels, len(SET_COLOURS))]
    out[labels < 0] = _UNLABELLED_RGB
    return out
