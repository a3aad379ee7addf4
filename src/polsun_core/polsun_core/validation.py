"""How the core rejects a setting: a ValueError whose message starts with the setting's name.

The nodes print that message as their one line before exit code 2, so a user reads which
parameter was wrong (the core's field names are the parameters' names, less a `_deg` suffix).
"""
from __future__ import annotations

from dataclasses import field
from typing import Any, NoReturn

import numpy as np
from numpy.typing import ArrayLike


def setting(default: Any, description: str, limits: tuple[float, float] | None = None) -> Any:
    """A settings dataclass's field that is also a node parameter of the same name: its
    description and range go with it, so the node's parameter table is built from the
    dataclass (polsun_common.parameters.field_parameter) and cannot drift from it."""
    return field(default=default, metadata={"description": description, "range": limits})


def invalid(name: str, message: str) -> NoReturn:
    """Raise the ValueError that names the setting `name`."""
    raise ValueError(f"{name}: {message}")


def per_sensor(name: str, value: ArrayLike, sensors: int) -> np.ndarray:
    """A setting given as one value for every sensor or one per sensor, as `sensors` floats.

    A list of another length is refused in one line that names the setting, the length it has
    and the lengths it may have.
    """
    values = np.atleast_1d(np.asarray(value, dtype=float))
    if values.ndim != 1 or values.size not in (1, sensors):
        invalid(name, f"got {values.size} values for {sensors} sensors: give one value for all "
                      f"sensors or {sensors}, one per sensor")
    return np.broadcast_to(values, (sensors,)).copy()
