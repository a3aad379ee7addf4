"""The simulated head as a frame source's step function, and its parameters.

The simulator's parameters are declared from `HeadSimConfig` itself: every field with a
description (polsun_core.validation `setting`) is a parameter of the same name, type, default and
range, so the two cannot drift apart. The site and the voltage noise are the head's shared
parameters (polsun_common.parameters); two names differ for the user's sake: the field `seed`
is `sim_seed` and `dropout` is `sensor_dropout` (flat triples).
"""
from __future__ import annotations

import dataclasses
import math
import threading
from collections import OrderedDict, deque
from typing import Any

from rclpy.parameter import Parameter

from polsun_common.parameters import ConfigError, ParameterSpec, field_parameter
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, SimBatch, SimCycle
from polsun_driver.sources import FrameCycle

TRUTH_BUFFER = 4096
# Simulated time per batch of the head simulator: live, and as fast as possible / log pace.
LIVE_BATCH_S = 0.01
FAST_BATCH_S = 0.1
MAX_BATCH = 1000
# Field -> parameter names that differ.
_RENAMED = {"seed": "sim_seed", "dropout": "sensor_dropout"}
# An empty array parameter cannot carry its type through YAML or -p: [-1] stands for "none".
_NONE = -1


def _spec(f: dataclasses.Field[Any]) -> ParameterSpec:
    empty = {"clouded_sensors": [_NONE], "dropout": [float(_NONE)]}
    return field_parameter(f, _RENAMED.get(f.name), empty.get(f.name) if not f.default else None,
                           scalar_or_list=f.name == "clouded_sensors")


SIM_FIELDS = tuple(f for f in dataclasses.fields(HeadSimConfig) if "description" in f.metadata)
SIM_PARAMETERS = (*(_spec(f) for f in SIM_FIELDS),
                  ParameterSpec("sim_duration_s", Parameter.Type.DOUBLE,
                                "s of simulated time, then the driver stops; 0 = no end.",
                                default=0.0, read_only=True, floating_range=(0.0, 1e9)),
                  ParameterSpec("publish_clock", Parameter.Type.BOOL,
                                "Publish /clock from the simulated observation time (run nodes "
                                "with use_sim_time).", default=False, read_only=True))


def sim_config(values: dict[str, Any]) -> HeadSimConfig:
    """The simulator's config from the parameter values (sim, site and head noise); raises
    ConfigError or ValueError naming the bad parameter."""
    settings: dict[str, Any] = {}
    for f in SIM_FIELDS:
        value = values[_RENAMED.get(f.name, f.name)]
        if isinstance(value, list | tuple):
            value = [] if list(value) == [_NONE] else list(value)
        settings[f.name] = value
    dropout = settings["dropout"]
    if len(dropout) % 3:
        raise ConfigError("parameter 'sensor_dropout': expected triples sensor_id, start_s, "
                          f"end_s, got {len(dropout)} values")
    settings["dropout"] = tuple((int(dropout[i]), dropout[i + 1], dropout[i + 2])
                                for i in range(0, len(dropout), 3))
    settings["clouded_sensors"] = tuple(settings["clouded_sensors"])
    if len(settings["cloud_degree_range"]) != 2:
        raise ConfigError("parameter 'cloud_degree_range': expected low, high, got "
                          f"{settings['cloud_degree_range']}")
    settings["cloud_degree_range"] = tuple(settings["cloud_degree_range"])
    noise = tuple(values["voltage_noise_stddev"])
    return HeadSimConfig(**settings, latitude_deg=values["latitude_deg"],
                         longitude_deg=values["longitude_deg"], altitude_m=values["altitude_m"],
                         voltage_noise_stddev=noise[0] if len(noise) == 1 else noise)


class SimulatedHead:
    """The simulator as the sim source's step function, remembering each cycle's truth.

    Cycles are simulated many at a time: a batch costs little more than one cycle (a
    fixed ~0.5 ms plus ~10 µs per cycle), which is what lets the simulated head run at 1 kHz.
    A live head (the source paced to the wall clock) takes batches of 10 ms of cycles, so
    simulating one fits in the idle time between two cycles instead of delaying the next.
    """

    def __init__(self, simulator: HeadSimulator, duration_s: float, live: bool) -> None:
        self._simulator = simulator
        self._duration_s = duration_s if duration_s > 0 else math.inf
        batch_s = LIVE_BATCH_S if live else FAST_BATCH_S
        self._chunk = max(1, min(MAX_BATCH, round(simulator.config.rate_hz * batch_s)))
        self._pending: deque[tuple[SimBatch, int, float, list[float], list[float], list[bool]]] = deque()
        self._truths: OrderedDict[float, tuple[SimBatch, int]] = OrderedDict()
        """Cycle k of its batch by stamp: its `SimCycle` is made only when its truth is asked for."""
        self._lock = threading.Lock()

    def __call__(self) -> FrameCycle | None:
        if not self._pending:
            batch = self._simulator.simulate_batch(self._chunk)
            # Python floats once a batch: the encoder takes them faster than numpy scalars.
            rows = zip(batch.time.tolist(), batch.u1.tolist(), batch.u2.tolist(), batch.present.tolist())
            self._pending.extend((batch, k, *row) for k, row in enumerate(rows))
        batch, k, time, u1, u2, present = self._pending.popleft()
        start = self._simulator.start_time
        assert start is not None  # simulate_batch has set it
        if time >= start + self._duration_s:
            return None
        with self._lock:
            self._truths[time] = (batch, k)
            while len(self._truths) > TRUTH_BUFFER:
                self._truths.popitem(last=False)
        return time, batch.sensor_ids, u1, u2, present

    def truth(self, stamp: float) -> SimCycle | None:
        """The truth of the cycle observed at `stamp` (the frames carry the simulated time)."""
        with self._lock:
            entry = self._truths.pop(stamp, None)
        return None if entry is None else entry[0][entry[1]]
