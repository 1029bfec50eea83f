"""JSON out of the project's values, written so that a reader never sees half a file.

Summaries, statistics and reports hold numpy scalars and arrays, tuples, paths and small
objects with a ``to_dict``; ``json_default`` turns each into JSON, and refuses anything
else by name rather than writing its repr.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def json_default(value: object) -> object:
    """``json.dumps(..., default=json_default)``: numpy values, tuples, paths, ``to_dict``."""
    to_dict = getattr(value, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    item = getattr(value, "item", None)
    if callable(item) and getattr(value, "ndim", None) == 0:  # a numpy scalar
        return item()
    to_list = getattr(value, "tolist", None)
    if callable(to_list):  # a numpy array
        return to_list()
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def dumps(value: Any, *, indent: int | None = 2, sort_keys: bool = False) -> str:
    return json.dumps(value, indent=indent, sort_keys=sort_keys, default=json_default)


def write_json(path: str | Path, value: Any, *, indent: int | None = 2, sort_keys=False) -> None:
    """Write ``value`` as JSON to ``path`` atomically (a temporary file, then a rename),
    creating the folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(dumps(value, indent=indent, sort_keys=sort_keys) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
