"""`ros2 run polsun_estimator calibrate BAG... -o calibration.yaml --params-file config/polsun.yaml
[--mode field|lab] [--sky-model rayleigh|berry]`.

field: recordings of `voltages` and `head_orientation` (head → ENU: a turntable's encoder or an
attitude source) at the site of the parameters, fitted under the sky the estimator's parameters
assume (`fit_sky_model`; a Berry sky's δ fitted from `neutral_point_distance_deg`). lab:
`voltages` and the stage angle of a reference polarizer over the sensors
(`sensor_msgs/JointState`, what a rotary-stage driver publishes). The fits are
polsun_core.calibration_fit; this reads the bags and writes the result as a ROS 2 parameters
file (`/**: ros__parameters:`) to pass after the head's own file, e.g.
`--params-file config/polsun.yaml --params-file calibration.yaml`. A lab file can be the field
fit's prior (`--prior-file`), as a start or kept fixed (`--keep-prior-file`).
"""
from __future__ import annotations

import argparse
import math
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import yaml
from geometry_msgs.msg import QuaternionStamped
from rclpy.serialization import deserialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState

from polsun_common.bags import EXIT_BAG_ERROR, BagError, BagReader
from polsun_common.parameters import HEAD_PARAMETERS, SITE_PARAMETERS, ConfigError, read_files
from polsun_common.runner import EXIT_BAD_CONFIG
from polsun_common.stamps import NS_PER_S, nanoseconds
from polsun_core import calibration as cal
from polsun_core import calibration_fit as cf
from polsun_core import calibration_parameters as cp
from polsun_core.calibration_fit import BoolArray, FloatArray
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head import ChannelStatus, HeadGeometry
from polsun_core.validation import per_sensor
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME
from polsun_estimator.process_bag import ORIENTATION, VOLTAGES
from polsun_msgs.msg import SensorVoltages

NAME = "calibrate"
EXIT_FIT_FAILED = 1
MAX_CYCLES = 20000
"""Cycles the fit takes at most, evenly spread over the recording (a 20-min turntable run at
10 Hz is 12000): more adds little once the orientations and sun positions are covered."""
ORIENTATION_MAX_AGE_S = 0.5
"""A cycle whose nearest orientation is further away in time than this is not used."""
PROVENANCE = "calibration_provenance"
STAGE = ("/joint_states", "sensor_msgs/msg/JointState")
LAB_KINDS = ("polarizer_offset", "unit_angle", "gain_u1", "gain_u2", "offset_u1", "offset_u2")
"""What a lab sweep determines, and what --keep-prior-file fixes in the field."""


class Recording:
    """What the bags hold, decimated: voltages in geometry order and the nearest orientation."""

    def __init__(self, geometry: HeadGeometry, stage_joint: str = "") -> None:
        self.geometry = geometry
        self.stage_joint = stage_joint
        self.stage_stamps: list[int] = []
        self.stage_positions: list[float] = []
        self.index = {sid: i for i, sid in enumerate(geometry.sensor_ids)}
        self.stamps: list[int] = []
        self.u1: list[list[float]] = []
        self.u2: list[list[float]] = []
        self.ok: list[list[bool]] = []
        self.orientation_stamps: list[int] = []
        self.quaternions: list[tuple[float, float, float, float]] = []
        self.unknown_sensors = 0
        self.without_orientation = 0

    def add_voltages(self, msg: SensorVoltages) -> None:
        n = self.geometry.size
        u1, u2, ok = [math.nan] * n, [math.nan] * n, [False] * n
        for c in msg.sensors:
            i = self.index.get(c.sensor_id)
            if i is None:
                self.unknown_sensors += 1
                continue
            u1[i], u2[i], ok[i] = c.u1, c.u2, c.status == ChannelStatus.OK
        self.stamps.append(nanoseconds(msg.header.stamp))
        self.u1.append(u1)
        self.u2.append(u2)
        self.ok.append(ok)

    def add_orientation(self, msg: QuaternionStamped) -> None:
        q = msg.quaternion
        self.orientation_stamps.append(nanoseconds(msg.header.stamp))
        self.quaternions.append((q.x, q.y, q.z, q.w))

    def add_stage(self, msg: JointState) -> None:
        names = list(msg.name)
        if self.stage_joint:
            if self.stage_joint not in names:
                return
            k = names.index(self.stage_joint)
        else:
            k = 0
        if k < len(msg.position):
            self.stage_stamps.append(nanoseconds(msg.header.stamp))
            self.stage_positions.append(float(msg.position[k]))

    def lab_data(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
        """(stamps s, stage angle, U1, U2, usable) of the cycles within the stage's record, the
        angle interpolated at each stamp (unwrapped, so a stage reporting (−π, π] is fine)."""
        joint = f"joint '{self.stage_joint}'" if self.stage_joint else "the first joint"
        if len(self.stage_stamps) < 2:
            raise ValueError(f"{STAGE[0]}: {len(self.stage_stamps)} positions of {joint}; "
                             "the lab fit needs the stage's sweep")
        order = np.argsort(self.stage_stamps, kind="stable")
        t = np.asarray(self.stage_stamps, dtype=np.int64)[order]
        angle = np.unwrap(np.asarray(self.stage_positions)[order])
        stamps = np.asarray(self.stamps, dtype=np.int64)
        inside = (stamps >= t[0]) & (stamps <= t[-1])
        self.without_orientation = int((~inside).sum())
        if not inside.any():
            raise ValueError(f"{STAGE[0]}: no voltages stamp within the stage's record")
        keep = np.nonzero(inside)[0]
        keep = keep[np.argsort(stamps[keep], kind="stable")]
        at = np.interp(stamps[keep].astype(float), t.astype(float), angle)
        return (stamps[keep] / NS_PER_S, at, np.asarray(self.u1)[keep], np.asarray(self.u2)[keep],
                np.asarray(self.ok)[keep])

    def field_data(self) -> cf.FieldData:
        """The cycles with an orientation within ORIENTATION_MAX_AGE_S, in stamp order."""
        if not self.stamps or not self.quaternions:
            raise ValueError(f"bags: {len(self.stamps)} voltages and {len(self.quaternions)} "
                             "head orientations; calibration needs both")
        stamps = np.asarray(self.stamps, dtype=np.int64)
        order = np.argsort(np.asarray(self.orientation_stamps, dtype=np.int64), kind="stable")
        o_stamps = np.asarray(self.orientation_stamps, dtype=np.int64)[order]
        right = np.clip(np.searchsorted(o_stamps, stamps), 0, len(o_stamps) - 1)
        left = np.clip(right - 1, 0, len(o_stamps) - 1)
        nearest = np.where(np.abs(o_stamps[left] - stamps) <= np.abs(o_stamps[right] - stamps),
                           left, right)
        matched = np.abs(o_stamps[nearest] - stamps) <= ORIENTATION_MAX_AGE_S * NS_PER_S
        self.without_orientation = int((~matched).sum())
        if not matched.any():
            raise ValueError("head_orientation: no orientation within "
                             f"{ORIENTATION_MAX_AGE_S} s of any voltages stamp")
        keep = np.nonzero(matched)[0]
        keep = keep[np.argsort(stamps[keep], kind="stable")]
        rotation = matrix_from_quaternion(np.asarray(self.quaternions)[order][nearest[keep]])
        return cf.FieldData(stamps[keep] / NS_PER_S, rotation, np.asarray(self.u1)[keep],
                            np.asarray(self.u2)[keep], np.asarray(self.ok)[keep])


def read_bags(paths: list[str], geometry: HeadGeometry, max_cycles: int = MAX_CYCLES,
              stream: TextIO = sys.stderr, second: tuple[str, str] = ORIENTATION,
              stage_joint: str = "") -> Recording:
    """Every bag's voltages (every k-th, at most `max_cycles` in all) and the `second` topic's
    messages (head orientations, or the stage's joint states)."""
    recording = Recording(geometry, stage_joint)
    types = {VOLTAGES[0]: SensorVoltages, ORIENTATION[0]: QuaternionStamped, STAGE[0]: JointState}
    readers = []
    try:
        for path in paths:
            reader = BagReader(path)
            readers.append(reader)
            topics = reader.topics()
            for topic, type_name in (VOLTAGES, second):
                if topics.get(topic, ("", 0))[0] != type_name:
                    found = ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(topics.items())) or "none"
                    raise BagError(f"{reader.path}: no {topic} topic of type {type_name} (topics: {found})")
        total = sum(r.topics()[VOLTAGES[0]][1] for r in readers)
        every = max(1, math.ceil(total / max_cycles))
        seen, shown = 0, -1
        for reader in readers:
            for topic, _, _, data in reader.messages([VOLTAGES[0], second[0]]):
                try:
                    msg = deserialize_message(data, types[topic])
                except RuntimeError as error:  # rmw's deserialisation failure
                    raise BagError(f"{reader.path}: a message on {topic} cannot be deserialized: "
                                   f"{error}") from None
                if topic == ORIENTATION[0]:
                    recording.add_orientation(msg)
                    continue
                if topic == STAGE[0]:
                    recording.add_stage(msg)
                    continue
                if seen % every == 0:
                    recording.add_voltages(msg)
                seen += 1
                percent = 100 * seen // max(total, 1)
                if percent // 10 != shown:
                    shown = percent // 10
                    print(f"{NAME}: read {seen}/{total} cycles ({percent} %)", file=stream, flush=True)
    finally:
        for reader in readers:
            reader.close()
    return recording


def _iso(seconds: float) -> str:
    return datetime.fromtimestamp(seconds, UTC).isoformat(timespec="milliseconds")


def parameters_document(geometry: HeadGeometry, result: cf.FitResult, time: FloatArray, mode: str,
                        site: cf.Site | None, bags: list[str], recording: Recording,
                        sky: cf.FieldSky | None = None) -> dict[str, Any]:
    """The calibration as a ROS 2 parameters file's content. The sky's fit (model, δ) goes into
    the provenance only: it was that day's sky, and the estimator fits its own."""
    values = cp.to_parameters(geometry, result.errors, result.head_covariance)
    where = {} if site is None else {"latitude_deg": site.latitude_deg,
                                     "longitude_deg": site.longitude_deg, "altitude_m": site.altitude_m}
    day: dict[str, Any] = {} if sky is None else {"sky_model": sky.sky_model}
    if sky is not None and cf.NEUTRAL_POINT_DISTANCE in result.names:
        day |= {"neutral_point_distance_deg": math.degrees(result.neutral_point_distance),
                "neutral_point_distance_stddev_deg":
                    math.degrees(result.stddev_of(cf.NEUTRAL_POINT_DISTANCE)),
                "neutral_point_distance_prior_deg": sky.neutral_point_distance_deg,
                "neutral_point_distance_prior_stddev_deg": sky.neutral_point_distance_stddev_deg}
    values[PROVENANCE] = {
        "mode": mode,
        "written": _iso(datetime.now(UTC).timestamp()),
        "bags": [str(Path(b).resolve()) for b in bags],
        "start": _iso(float(time[0])), "end": _iso(float(time[-1])),
        "duration_s": float(time[-1] - time[0]),
        **where,
        "cycles": result.cycles, "cycles_used": result.cycles_used,
        "cycles_unmatched": recording.without_orientation,
        "samples_used": result.samples_used, "samples_rejected": result.samples_rejected,
        "samples_unusable": result.samples_unusable,
        "residual_rms_before_v": result.rms_before_v, "residual_rms_after_v": result.rms_after_v,
        "chi2_per_dof": result.chi2_per_dof, "condition": result.condition,
        **day,
        "degree_scale": result.dop_scale, "degree_scale_stddev": result.stddev_of(cf.DOP_SCALE),
        "held": [f"{h.name}: {h.reason}" for h in result.held] or [""],
        "fixed": list(result.fixed) or [""],
    }
    return {"/**": {"ros__parameters": values}}


def prior_from_file(path: str, geometry: HeadGeometry, keep: bool) -> cf.Prior:
    """A calibration file (e.g. from the lab) as the prior of a fit: its values as the mean and
    its σ, or with `keep` the lab's kinds (LAB_KINDS) fixed at its values."""
    try:
        document = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        values = document["/**"]["ros__parameters"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as error:
        raise ConfigError(f"--prior-file {path}: not a parameters file with a '/**' section "
                          f"({type(error).__name__})") from None
    known = cp.from_parameters(values, geometry.sensor_ids)
    mean = cal.SensorErrors(
        np.angle(np.exp(1j * (known.geometry.mount_azimuth - geometry.mount_azimuth))),
        known.geometry.mount_elevation - geometry.mount_elevation, known.errors.roll,
        known.errors.polarizer_offset, known.geometry.unit_angle - geometry.unit_angle,
        known.errors.gain, known.errors.offset)
    stddev = np.sqrt(np.diag(known.covariance)).reshape(geometry.size, len(cal.KINDS)).copy()
    default = cf.Prior.default(geometry.size).stddev
    for j, kind in enumerate(cal.KINDS):
        if kind not in LAB_KINDS:
            stddev[:, j] = default[:, j]
        elif keep:
            stddev[:, j] = 0.0
    return cf.Prior(mean, stddev)


def write_document(path: Path, document: dict[str, Any], header: list[str]) -> None:
    """Write atomically: a failed run leaves any older file in place."""
    text = "".join(f"# {line}\n" for line in header) + yaml.safe_dump(
        document, default_flow_style=None, sort_keys=False, allow_unicode=True, width=100)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def say(text: str) -> None:
    """Progress of the fit, on stderr like the reading's."""
    print(f"{NAME}: {text}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(
        prog=NAME, description="Calibrate a sensor head from recorded voltages and orientations.")
    parser.add_argument("bags", nargs="+", help="bags to read: rosbag2 directories, .mcap or .db3")
    parser.add_argument("-o", "--output", required=True, help="parameters file to write (YAML)")
    parser.add_argument("--params-file", action="append", default=[],
                        help="the head's parameter YAML, as for the nodes (repeatable)")
    parser.add_argument("--mode", choices=["field", "lab"], default="field",
                        help="field: the sky at a known site, the head turning (default); lab: a "
                             f"reference polarizer on a rotary stage ({STAGE[0]})")
    parser.add_argument("--stage-joint", default="",
                        help="lab: the stage's joint in the JointState messages (default: the first)")
    parser.add_argument("--max-cycles", type=int, default=MAX_CYCLES,
                        help=f"cycles the fit takes at most, spread evenly (default {MAX_CYCLES})")
    parser.add_argument("--prior", action="append", default=[], metavar="KIND=STDDEV",
                        help="prior 1σ of a kind of parameter (deg for angles, relative for gains, "
                             f"V for offsets; 0 fixes it); kinds: {', '.join(cal.KINDS)}")
    parser.add_argument("--prior-file", default="",
                        help="a calibration file (a lab one) to start from: its values and σ")
    parser.add_argument("--keep-prior-file", action="store_true",
                        help="keep the prior file's polarizer angles, gains and offsets fixed")
    parser.add_argument("--sky-model", choices=["rayleigh", "berry"], default=None,
                        help="field: the sky to fit under (default: the estimator's fit_sky_model, "
                             "'' being rayleigh)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        tables = ((HEAD_PARAMETERS, SITE_PARAMETERS, ESTIMATOR_PARAMETERS) if args.mode == "field"
                  else (HEAD_PARAMETERS,))
        head, *rest = read_files(NODE_NAME, args.params_file, tables, argv)
        geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                             head["mount_elevation_deg"], head["unit_angle_deg"])
        noise = per_sensor("voltage_noise_stddev", head["voltage_noise_stddev"], geometry.size)
        site, sky = None, None
        if rest:
            where, estimator = rest
            site = cf.Site(where["latitude_deg"], where["longitude_deg"], where["altitude_m"])
            sky = cf.FieldSky.of_estimator(args.sky_model or estimator["fit_sky_model"],
                                           estimator["neutral_point_distance_deg"])
        prior = (prior_from_file(args.prior_file, geometry, args.keep_prior_file) if args.prior_file
                 else cf.Prior.default(geometry.size))
        overrides = _prior_overrides(args.prior)
        for kind, value in overrides.items():
            prior.stddev[:, cal.KINDS.index(kind)] = value
        if args.max_cycles < 1:
            raise ConfigError(f"--max-cycles: must be >= 1, got {args.max_cycles}")
    except (ConfigError, ValueError) as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIG
    try:
        if site is not None:
            recording = read_bags(args.bags, geometry, args.max_cycles)
            data = recording.field_data()
            time = data.time
            result = cf.fit_field(geometry, data, site, noise, prior, progress=say, sky=sky)
        else:
            recording = read_bags(args.bags, geometry, args.max_cycles, second=STAGE,
                                  stage_joint=args.stage_joint)
            time, angle, u1, u2, usable = recording.lab_data()
            result = cf.fit_lab(geometry, angle, u1, u2, usable, noise, prior, progress=say)
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    except ValueError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_FIT_FAILED
    except KeyboardInterrupt:
        print(f"{NAME}: interrupted; nothing written", file=sys.stderr, flush=True)
        return 130
    lines = cf.summary(result)
    print("\n".join(lines), flush=True)
    document = parameters_document(geometry, result, time, args.mode, site, args.bags, recording, sky)
    try:
        write_document(Path(args.output), document, [
            f"polsun head calibration ({NAME}, {args.mode} mode): pass after the head's own "
            "parameters file", *lines[:3]])
    except OSError as error:
        print(f"{NAME}: {args.output}: cannot write: {error.strerror}", file=sys.stderr, flush=True)
        return EXIT_FIT_FAILED
    print(f"{NAME}: wrote {args.output}", flush=True)
    return 0


def _prior_overrides(items: list[str]) -> dict[str, float]:
    """--prior KIND=STDDEV in the user's units → SI."""
    out = {}
    for item in items:
        kind, _, text = item.partition("=")
        if kind not in cal.KINDS:
            raise ConfigError(f"--prior {item}: unknown kind '{kind}', expected one of "
                              f"{', '.join(cal.KINDS)}")
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--prior {item}: '{text}' is not a number") from None
        if not (math.isfinite(value) and value >= 0.0):
            raise ConfigError(f"--prior {item}: must be >= 0")
        out[kind] = math.radians(value) if kind in cal.PER_SENSOR else value
    return out


if __name__ == "__main__":
    sys.exit(main())
