"""Recorded tracks (pedestrians, drifters, tracked particles) in the formats other tools
write: ETH/BIWI ``obsmat.txt`` folders, ``frame id x y`` text files (ETH and UCY, as
trajectory-prediction code ships them) and CSV with a ``t,id,x,y`` header, a file or a
folder, told apart by content. ``load_tracks`` reads any of them strictly (the main file)
and leniently (the files beside it); docs/crowd.md has the formats and the timing rules.
"""

from swarm.wire.tracks.model import Homography, Timing, TrackFormatError, Tracks
from swarm.wire.tracks.read import add_timing_arguments, load_tracks, main_file, tracks_from_arrays
from swarm.wire.tracks.timing import DEFAULT_FPS
from swarm.wire.tracks.write import write_annotations, write_csv, write_obsmat, write_plain

__all__ = [
    "DEFAULT_FPS",
    "Homography",
    "Timing",
    "TrackFormatError",
    "Tracks",
    "add_timing_arguments",
    "load_tracks",
    "main_file",
    "tracks_from_arrays",
    "write_annotations",
    "write_csv",
    "write_obsmat",
    "write_plain",
]
