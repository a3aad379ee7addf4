"""polsun_common's small helpers: the simulator's parameter table."""
from __future__ import annotations

import dataclasses

import pytest

from polsun_common.parameters import HEAD_PARAMETERS, SITE_PARAMETERS
from polsun_core.head_sim import HeadSimConfig
from polsun_driver.simulated_head import SIM_FIELDS, SIM_PARAMETERS, sim_config

pytestmark = pytest.mark.ros


def test_every_described_simulator_setting_is_a_parameter_with_its_default():
    specs = {spec.name: spec for spec in SIM_PARAMETERS}
    renamed = {"seed": "sim_seed", "dropout": "sensor_dropout"}
    assert {renamed.get(f.name, f.name) for f in SIM_FIELDS} <= set(specs)
    for f in SIM_FIELDS:
        default = specs[renamed.get(f.name, f.name)].default
        expected = list(f.default) if isinstance(f.default, tuple) else f.default
        assert default == (expected or [-1] if isinstance(expected, list) else expected), f.name


def test_parameter_defaults_give_the_simulators_own_defaults():
    values = {spec.name: spec.default for spec in SIM_PARAMETERS + HEAD_PARAMETERS}
    values.update(latitude_deg=10.0, longitude_deg=20.0, altitude_m=30.0,
                  voltage_noise_stddev=[0.0])
    expected = dataclasses.replace(HeadSimConfig(), latitude_deg=10.0, longitude_deg=20.0,
                                   altitude_m=30.0)
    assert sim_config(values) == expected
    assert {s.name for s in SITE_PARAMETERS} == {"latitude_deg", "longitude_deg", "altitude_m"}
