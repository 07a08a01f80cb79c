"""Named arrays as a compressed ``.npz``, written atomically."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping

import numpy as np

from .atomic import atomic_output


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray], *, protect: tuple[str | Path, ...] = ()) -> Path:
    """Write ``arrays`` (name → array) compressed; the file appears complete or not at all."""
    path = Path(path)
    buffer = io.BytesIO()
    # numpy's stub lets a keyword be allow_pickle: no array is named so.
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]
    with atomic_output(path, protect=protect) as tmp:
        tmp.write_bytes(buffer.getvalue())
    return path
