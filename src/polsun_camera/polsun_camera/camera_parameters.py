"""The camera node's parameters, one table for the live node and process_camera_bag, and their
mapping onto the core's CameraConfig and, for the sun estimate, EstimatorConfig.

The camera head's settings are declared from `polsun_core.camera.CameraConfig` itself (every
field made with `setting` is a parameter of the same name, type, default and range), so the two
cannot drift apart; a parameter cannot be None, so 0 stands for the fields' None
(`saturation_dn`: the encoding's top code; `gain_e_per_dn`: the noise measured from each frame).
The mask is an image file rather than an array.

The sun estimate's settings are the estimator's own parameters (polsun_estimator's table, the
same names, meanings and defaults), read-only here, less those that are not the camera's
(CAMERA_NOT_ESTIMATOR): the node fuses no window and takes no head orientation, so neither the
window nor the ephemeris sign.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from rclpy.parameter import Parameter

from polsun_common.parameters import HEAD_PARAMETERS, ConfigError, ParameterSpec, field_parameter
from polsun_core.camera import CameraConfig
from polsun_core.pipeline import EstimatorConfig
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, estimator_config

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

CAMERA_NOT_ESTIMATOR = ("window_cycles", "ephemeris_sign", "ephemeris_elevation_stddev_deg",
                        "world_frame_id", "input_timeout_s", "diagnostics_period_s")
"""The estimator's parameters the camera does not take: no window, no head orientation (so no
ephemeris sign), and its own input timeout and diagnostics period."""
SUN_ESTIMATE_PARAMETERS = tuple(dataclasses.replace(spec, read_only=True) for spec in ESTIMATOR_PARAMETERS
                                if spec.name not in CAMERA_NOT_ESTIMATOR)
"""The camera's sun estimate: the estimator's parameters, read at start-up."""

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


def _listed(spec: ParameterSpec) -> Any:
    """A spec's default as its declared value reads (a one-or-many parameter as a list)."""
    return [spec.default] if spec.scalar_or_list and not isinstance(spec.default, list) else spec.default


def block_estimator_config(values: dict[str, Any]) -> EstimatorConfig:
    """The sun estimate's settings from the camera's values (the estimator's mapping,
    polsun_estimator.estimator_parameters.estimator_config, with the estimator's defaults for
    what the camera does not take); raises ValueError naming the bad parameter."""
    defaults = {spec.name: _listed(spec) for spec in HEAD_PARAMETERS + ESTIMATOR_PARAMETERS}
    taken = {spec.name: values[spec.name] for spec in SUN_ESTIMATE_PARAMETERS}
    return estimator_config({**defaults, **taken})
