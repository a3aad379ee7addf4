"""The estimator's parameters, one table for the live node, process_bag and every tool that
runs the estimator's core with the estimator's settings, and their mapping onto the core's
EstimatorConfig."""
from __future__ import annotations

import math

from rclpy.parameter import Parameter

from polsun_common.parameters import HEAD_PARAMETERS, ParameterSpec
from polsun_core.pipeline import EstimatorConfig

NODE_NAME = "polsun_estimator"

ESTIMATOR_PARAMETERS = (
    ParameterSpec("solver", Parameter.Type.STRING,
                  "seed_lsq (seed eqs. 13-15), eigen (weighted TLS) or ml (maximum likelihood).",
                  default="ml"),
    ParameterSpec("min_degree_of_polarization", Parameter.Type.DOUBLE,
                  "Single-scattering estimator (fit_sky_model ''): sensors seeing a degree of "
                  "polarization below this are not used (cloud). The sky fit has no such gate: see "
                  "cloud_degree_fraction.", default=0.05, floating_range=(0.0, 0.99)),
    ParameterSpec("window_cycles", Parameter.Type.INTEGER,
                  "Cycles fused (needs head_orientation; 1 = current cycle only).",
                  default=1, integer_range=(1, 1000)),
    ParameterSpec("hemisphere_prior_axis", Parameter.Type.DOUBLE_ARRAY,
                  "The sun is taken on this axis' side when continuity cannot decide (head frame).",
                  default=[0.0, 0.0, 1.0]),
    ParameterSpec("max_sign_error_probability", Parameter.Type.DOUBLE,
                  "Above this probability of a wrong sign (the sun's elevation against its own "
                  "1σ, the hemisphere prior or the ephemeris, and continuity) the estimate is "
                  "AMBIGUOUS.", default=1e-3, floating_range=(1e-12, 0.49)),
    ParameterSpec("ephemeris_sign", Parameter.Type.BOOL,
                  "Take the sign's evidence from the ephemeris sun's elevation (needs "
                  "head_orientation and the site parameters) instead of the hemisphere prior.",
                  default=False, read_only=True),
    ParameterSpec("ephemeris_elevation_stddev_deg", Parameter.Type.DOUBLE,
                  "deg, 1σ of the ephemeris sun's elevation in the head frame (the tilt of "
                  "head_orientation dominates).", default=0.5, floating_range=(1e-6, 30.0)),
    ParameterSpec("degeneracy_threshold", Parameter.Type.DOUBLE,
                  "Smallest accepted reciprocal condition of the Fisher information.",
                  default=1e-3, floating_range=(1e-12, 0.5)),
    ParameterSpec("chi2_significance", Parameter.Type.DOUBLE,
                  "False-alarm probability of the residual test that drops outlier sensors.",
                  default=1e-3, floating_range=(1e-12, 0.5)),
    ParameterSpec("fit_sky_model", Parameter.Type.STRING,
                  "berry or rayleigh = the sky fit under that model: model-error weights, covariance "
                  "inflation, no degree gate but the cloud test (cloud_degree_fraction), berry's "
                  "neutral-point distance fitted; '' = the single-scattering estimator, the "
                  "fastest, for heads at 1 kHz (docs/sky.md).", default="berry"),
    ParameterSpec("cloud_degree_fraction", Parameter.Type.DOUBLE,
                  "Sky fit: a sensor whose degree of polarization is significantly below this "
                  "fraction of the degree the sky model predicts there (times the cycle's maximum "
                  "degree) is clouded and not used; 0 = no such test.", default=0.5,
                  floating_range=(0.0, 1.0)),
    ParameterSpec("neutral_point_distance_deg", Parameter.Type.DOUBLE,
                  "deg, berry: the neutral points' distance from the sun (the fit's start; calibrate's "
                  "prior of its own δ).",
                  default=20.0, floating_range=(0.0, 45.0)),
    ParameterSpec("fit_neutral_point_distance", Parameter.Type.BOOL,
                  "berry: fit the neutral-point distance over the window (else keep it).", default=True),
    ParameterSpec("model_error", Parameter.Type.STRING,
                  "Single-scattering estimator (fit_sky_model ''): auto = model-error weights and "
                  "covariance inflation while the window's angle or degree residuals show a sky "
                  "it does not explain; always; never (docs/sky.md).", default="auto"),
    ParameterSpec("model_error_deg", Parameter.Type.DOUBLE,
                  "deg, 1σ of the sky model's angle at degree 1, growing as 1/d towards the sun, "
                  "antisun and neutral points; -1 = the model's default (rayleigh and single "
                  "scattering 1.5, berry 0).", default=-1.0, floating_range=(-1.0, 30.0)),
    ParameterSpec("nuisance_window_cycles", Parameter.Type.INTEGER,
                  "Effective window (cycles) of the model-error tests, the chi2/dof inflation and "
                  "the neutral-point fit.", default=200, integer_range=(1, 1000000)),
    ParameterSpec("world_frame_id", Parameter.Type.STRING,
                  "The fixed frame head_orientation is given in (its header.frame_id, the "
                  "driver's world_frame_id); an orientation in another frame is rejected.",
                  default="enu", read_only=True),
    ParameterSpec("input_timeout_s", Parameter.Type.DOUBLE,
                  "s of wall-clock time without voltages before diagnostics report the input lost.",
                  default=1.0, read_only=True, floating_range=(0.01, 3600.0)),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)
TUNABLE = {spec.name: spec for spec in HEAD_PARAMETERS + ESTIMATOR_PARAMETERS if not spec.read_only}
"""The parameters `ros2 param set` may change, by name."""


def estimator_config(values: dict) -> EstimatorConfig:
    """The core's config from parameter values; raises ValueError naming the bad field."""
    noise = tuple(values["voltage_noise_stddev"])
    return EstimatorConfig(
        solver=values["solver"],
        min_degree_of_polarization=values["min_degree_of_polarization"],
        voltage_noise_stddev=noise[0] if len(noise) == 1 else noise,
        window_cycles=values["window_cycles"],
        hemisphere_prior_axis=tuple(values["hemisphere_prior_axis"]),
        max_sign_error_probability=values["max_sign_error_probability"],
        sun_elevation_stddev=math.radians(values["ephemeris_elevation_stddev_deg"]),
        degeneracy_threshold=values["degeneracy_threshold"],
        chi2_significance=values["chi2_significance"],
        fit_sky_model=values["fit_sky_model"],
        cloud_degree_fraction=values["cloud_degree_fraction"],
        neutral_point_distance_deg=values["neutral_point_distance_deg"],
        fit_neutral_point_distance=values["fit_neutral_point_distance"],
        model_error=values["model_error"],
        model_error_deg=values["model_error_deg"],
        nuisance_window_cycles=values["nuisance_window_cycles"],
    )
