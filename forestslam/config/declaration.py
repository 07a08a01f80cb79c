"""How a config field is declared: its default, unit, meaning and allowed range."""

from __future__ import annotations

from dataclasses import field
from typing import Any


def param(
    default: Any, unit: str, help: str, min: float | None = None, max: float | None = None, choices: tuple | None = None
) -> Any:
    """A config field with its unit, meaning and allowed range (inclusive)."""
    return field(default=default, metadata={"unit": unit, "help": help, "min": min, "max": max, "choices": choices})
