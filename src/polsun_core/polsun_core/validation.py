"""How the core rejects a setting: a ValueError whose message starts with the setting's name.

The nodes print that message as their one line before exit code 2, so a user reads which
parameter was wrong (the core's field names are the parameters' names, less a `_deg` suffix).
"""
from __future__ import annotations

from typing import NoReturn


def invalid(name: str, message: str) -> NoReturn:
    """Raise the ValueError that names the setting `name`."""
    raise ValueError(f"{name}: {message}")
