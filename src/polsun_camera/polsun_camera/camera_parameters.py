"""The camera node's parameters, one table for the live node and process_camera_bag, and their
mapping onto the core's CameraConfig.

The camera head's settings are declared from `polsun_core.camera.CameraConfig` itself (every
field made with `setting` is a parameter of the same name, type, default and range), so the two
cannot drift apart; a parameter cannot be None, so 0 stands for the fields' None
(`saturation_dn`: the encoding's top code; `gain_e_per_dn`: the noise measured from each frame).
The mask is an image file rather than an array.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from rclpy.parameter import Parameter

from polsun_common.parameters import ConfigError, ParameterSpec, field_parameter
from polsun_core.camera import CameraConfig

NODE_NAME = "polsun_camera"

_UNSET = {"saturation_dn": 0.0, "gain_e_per_dn": 0.0, "read_noise_e": 0.0}
"""The parameter's value that stands for a field's None."""
CONFIG_FIELDS = tuple(f for f in dataclasses.fields(CameraConfig) if "description" in f.metadata)

CAMERA_PARAMETERS = (
    *(field_parameter(f, default=_UNSET.get(f.name)) for f in CONFIG_FIELDS),
    ParameterSpec("mask_file", Parameter.Type.STRING,
                  "An image of the camera's size (PNG), nonzero = excluded (mast, vehicle, "
                  "trees, the horizon); empty = no mask.", default="", read_only=True),
    ParameterSpec("camera_frame_id", Parameter.Type.STRING,
                  "The camera's optical frame (the head frame) for the outputs; empty = the "
                  "image's header.frame_id.", default="", read_only=True),
)

CAMERA_NODE_PARAMETERS = (
    ParameterSpec("input_timeout_s", Parameter.Type.DOUBLE,
                  "s of wall-clock time without image_raw before diagnostics report the input lost.",
                  default=5.0, read_only=True, floating_range=(0.01, 3600.0)),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)


def read_mask(path: str) -> np.ndarray:
    """A mask image as a 2-D array, nonzero = excluded (any colour channel; alpha ignored).

    Raises ConfigError naming `mask_file` when it cannot be read."""
    # Pillow only when a mask is given: it costs the node's start-up otherwise.
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            # a palette's indices say nothing of black: its colours do
            pixels = np.asarray(image.convert("RGBA") if image.mode in ("P", "PA") else image)
    except (OSError, UnidentifiedImageError) as error:
        raise ConfigError(f"parameter 'mask_file': cannot read {path!r}: {error}") from None
    if pixels.ndim == 3:  # grey and alpha, RGB, RGBA: the colour channels
        pixels = pixels[..., :3 if pixels.shape[-1] >= 3 else 1].max(axis=-1)
    return pixels


def camera_config(values: dict[str, Any]) -> CameraConfig:
    """The core's config from parameter values; raises ValueError (ConfigError) naming the bad
    parameter."""
    settings = {f.name: values[f.name] for f in CONFIG_FIELDS}
    settings["layout_deg"] = tuple(settings["layout_deg"])
    gain, read = settings["gain_e_per_dn"], settings["read_noise_e"]
    if gain == _UNSET["gain_e_per_dn"]:
        if read != _UNSET["read_noise_e"]:
            raise ConfigError("parameter 'read_noise_e': goes with gain_e_per_dn, which is 0 "
                              "(the noise measured from each frame)")
        settings["gain_e_per_dn"] = settings["read_noise_e"] = None
    if settings["saturation_dn"] == _UNSET["saturation_dn"]:
        settings["saturation_dn"] = None
    mask = read_mask(values["mask_file"]) if values["mask_file"] else None
    return CameraConfig(**settings, mask=mask)

