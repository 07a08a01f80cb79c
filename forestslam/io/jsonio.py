"""JSON outputs (scene descriptions, summaries, reports), written atomically."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_output


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON (numpy values converted)."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_default) + "\n", encoding="utf-8")
