"""Coherent sets of a crowd: the protocol that feeds pedestrian tracks to the estimator.

Pure functions and small state objects, no zenoh: ``swarm crowd`` (estimator.crowd.cli)
runs them on a recording, ``swarm crowd-live`` (estimator.services.crowd_live) on
observations arriving over zenoh, and both give the same sets for the same data. The
protocol (docs/crowd.md): bins of annotation steps, each pedestrian's first position in
the window as the reference, held outside its track; the sets become regions (entry,
exit, waiting, other) and are checked against the dataset's groups and destinations.
"""

from estimator.crowd.binning import (
    BinAccumulator,
    CrowdWindow,
    bin_of,
    sequence_window,
    window_from_bins,
)
from estimator.crowd.fit import CrowdFit, first_positions, fit_window, hold_filled, matched_labels
from estimator.crowd.monitor import CrowdEstimate, CrowdMonitor, online_estimates, scene_hull
from estimator.crowd.settings import AGGREGATES, FILLS, CrowdSettings
from estimator.crowd.validation import GroupAgreement, group_agreement

__all__ = [
    "AGGREGATES",
    "FILLS",
    "BinAccumulator",
    "CrowdEstimate",
    "CrowdFit",
    "CrowdMonitor",
    "CrowdSettings",
    "CrowdWindow",
    "GroupAgreement",
    "bin_of",
    "first_positions",
    "fit_window",
    "group_agreement",
    "hold_filled",
    "matched_labels",
    "online_estimates",
    "scene_hull",
    "sequence_window",
    "window_from_bins",
]
