"""What the running command has done so far, for the messages :func:`forestslam.cli.main` prints when
it ends: verbose or not, interrupted or terminated, and what was finished before an interrupt."""

from __future__ import annotations

from typing import Any

STATE: dict[str, Any] = {"verbose": False, "terminated": False, "interrupted": False, "finished": None}
