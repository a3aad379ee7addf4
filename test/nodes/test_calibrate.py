"""`calibrate`: bags in, a parameters file out that matches the core's fit under the estimator's
sky; bad bags refused."""
from __future__ import annotations

import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_prefix
from conftest import load_script, made_once

from polsun_core import calibration as cal
from polsun_core import calibration_fit as cf
from polsun_core.head import ChannelStatus, HeadGeometry

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "polsun.yaml"
bench = load_script("bench/process_bag_throughput.py")
HEAD = bench.HEAD
ERRORS = {"sim_start_time": "2015-07-07T01:00:00Z", "turntable_step_deg": 30.0,
          "turntable_dwell_s": 5.0, "turntable_max_deg": 330.0, "mount_error_stddev_deg": 0.5,
          "roll_error_stddev_deg": 0.5, "polarizer_offset_stddev_deg": 1.0,
          "unit_angle_error_stddev_deg": 0.5, "gain_error_stddev": 0.02,
          "offset_error_stddev_v": 0.005, "cloud_probability": 0.1, "seed": 3,
          "latitude_deg": HEAD["latitude_deg"], "longitude_deg": HEAD["longitude_deg"],
          "altitude_m": HEAD["altitude_m"]}


def calibrate(*args: str) -> subprocess.CompletedProcess:
    exe = Path(get_package_prefix("polsun_estimator")) / "lib" / "polsun_estimator" / "calibrate"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    batch = bench.simulate(1200, **ERRORS)
    path = tmp_path_factory.mktemp("field") / "turntable"
    bench.write_simulated_bag(path, batch, storage="sqlite3", orientation=True)
    return path, batch


def test_calibration_file_holds_the_cores_fit(tmp_path, recording):
    path, batch = recording
    out = tmp_path / "calibration.yaml"
    # the core's fit under its default sky, Rayleigh's (the estimator's berry: the tests below)
    result = calibrate(str(path), "-o", str(out), "--params-file", str(CONFIG), "--sky-model", "rayleigh")
    assert result.returncode == 0, result.stderr
    assert "residual RMS" in result.stdout and "held: roll[0]" in result.stdout
    assert "; sky rayleigh, d scale" in result.stdout

    assert "read 1200/1200 cycles (100 %)" in result.stderr
    values = yaml.safe_load(out.read_text())["/**"]["ros__parameters"]
    # the oracle: the core's fit on the simulator's own arrays
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    site = cf.Site(HEAD["latitude_deg"], HEAD["longitude_deg"], HEAD["altitude_m"])
    fit = cf.fit_field(geometry, cf.FieldData(batch.time, batch.rotation, batch.u1, batch.u2,
                                              batch.status == ChannelStatus.OK),
                       site, HEAD["voltage_noise_stddev"])
    np.testing.assert_allclose(values["channel_gain_u1"], 1.0 + fit.errors.gain[:, 0], atol=1e-7)
    np.testing.assert_allclose(values["channel_offset_u2_v"], fit.errors.offset[:, 1], atol=1e-8)
    np.testing.assert_allclose(values["polarizer_offset_deg"], np.degrees(fit.errors.polarizer_offset),
                               atol=1e-5)
    assert values["calibration_sensor_ids"] == HEAD["sensor_ids"]
    assert len(values["calibration_covariance"]) == (9 * 6) ** 2
    provenance = values["calibration_provenance"]
    assert provenance["bags"] == [str(path.resolve())]
    assert provenance["cycles"] == 1200 and provenance["samples_rejected"] == fit.samples_rejected
    assert provenance["residual_rms_after_v"] == pytest.approx(fit.rms_after_v, rel=1e-6)
    assert provenance["start"].startswith("2015-07-07T01:00:00")
    assert any(h.startswith("roll[3]: ") for h in provenance["held"])
    assert math.isclose(provenance["latitude_deg"], HEAD["latitude_deg"])
    assert provenance["sky_model"] == "rayleigh" and "neutral_point_distance_deg" not in provenance


BERRY = {**ERRORS, "sky_model": "berry", "max_degree_of_polarization": 0.6,
         "neutral_point_distance_deg": 15.0, "seed": 4}


def sky_file(path: Path, fit_sky_model: str, **more: float) -> Path:
    """An estimator's parameters file choosing its sky, to pass after the head's."""
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"fit_sky_model": fit_sky_model, **more}}}))
    return path


@pytest.fixture(scope="module")
def berry_recording(tmp_path_factory):
    batch = bench.simulate(1200, **BERRY)
    path = tmp_path_factory.mktemp("berry") / "turntable"
    bench.write_simulated_bag(path, batch, orientation=True)
    return path, batch


def test_calibration_under_the_estimators_berry_sky(tmp_path, berry_recording):
    """fit_sky_model and neutral_point_distance_deg as the estimator reads them: the fit is the
    core's under Berry, δ named in the summary and kept in the provenance, not in the head's
    parameters (the estimator fits its own)."""
    from polsun_common.parameters import read_files
    from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME

    path, batch = berry_recording
    out = tmp_path / "calibration.yaml"
    sky = sky_file(tmp_path / "sky.yaml", "berry", neutral_point_distance_deg=18.0)
    result = calibrate(str(path), "-o", str(out), "--params-file", str(CONFIG), "--params-file", str(sky))
    assert result.returncode == 0, result.stderr
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    site = cf.Site(HEAD["latitude_deg"], HEAD["longitude_deg"], HEAD["altitude_m"])
    fit = cf.fit_field(geometry, cf.FieldData(batch.time, batch.rotation, batch.u1, batch.u2,
                                              batch.status == ChannelStatus.OK),
                       site, HEAD["voltage_noise_stddev"], sky=cf.FieldSky("berry", 18.0))
    delta = math.degrees(fit.neutral_point_distance)
    sd = math.degrees(fit.stddev_of(cf.NEUTRAL_POINT_DISTANCE))
    assert abs(delta - BERRY["neutral_point_distance_deg"]) < 3 * sd < 1.5
    # the bag's round trip moves the solution by a fraction of the solver's tolerance
    line = next(line for line in result.stdout.splitlines() if line.startswith("condition"))
    shown = re.search(r"; sky berry, d scale ([\d.]+) ± [\d.]+, neutral points ([\d.]+)° ± ([\d.]+)° ", line)
    assert shown, line
    assert float(shown[1]) == pytest.approx(fit.dop_scale, abs=2e-4)
    assert float(shown[2]) == pytest.approx(delta, abs=0.01 * sd + 1e-3)
    assert float(shown[3]) == pytest.approx(sd, abs=1e-3)
    values = yaml.safe_load(out.read_text())["/**"]["ros__parameters"]
    sd_head = fit.stddev[:9 * 6].reshape(6, 9)
    for name, kind, want in (("channel_gain_u2", "gain_u2", 1.0 + fit.errors.gain[:, 1]),
                             ("polarizer_offset_deg", "polarizer_offset",
                              np.degrees(fit.errors.polarizer_offset))):
        sd_kind = sd_head[:, cal.KINDS.index(kind)] * (180.0 / math.pi if name.endswith("_deg") else 1.0)
        assert np.all(np.abs(np.asarray(values[name]) - want) < 0.05 * sd_kind), name
    np.testing.assert_allclose(values["calibration_covariance"], fit.head_covariance.ravel(),
                               atol=0.05 * np.max(fit.head_covariance))
    provenance = values["calibration_provenance"]
    assert provenance["sky_model"] == "berry"
    assert provenance["neutral_point_distance_deg"] == pytest.approx(delta, abs=0.01 * sd)
    assert provenance["neutral_point_distance_stddev_deg"] == pytest.approx(sd, rel=1e-4)
    assert provenance["neutral_point_distance_prior_deg"] == 18.0
    assert provenance["neutral_point_distance_prior_stddev_deg"] == 5.0
    # the estimator given the file keeps its own δ
    estimator = read_files(NODE_NAME, [str(CONFIG), str(out)], (ESTIMATOR_PARAMETERS,), [])[0]
    assert estimator["neutral_point_distance_deg"] == 20.0


def test_sky_model_on_the_command_line_wins(tmp_path, berry_recording):
    out = tmp_path / "calibration.yaml"
    berry = sky_file(tmp_path / "berry.yaml", "berry")
    result = calibrate(str(berry_recording[0]), "-o", str(out), "--params-file", str(CONFIG),
                       "--params-file", str(berry), "--sky-model", "rayleigh")
    assert result.returncode == 0, result.stderr
    assert "sky rayleigh" in result.stdout and "neutral points" not in result.stdout
    provenance = yaml.safe_load(out.read_text())["/**"]["ros__parameters"]["calibration_provenance"]
    assert provenance["sky_model"] == "rayleigh" and "neutral_point_distance_deg" not in provenance
    mie = sky_file(tmp_path / "mie.yaml", "mie")
    result = calibrate(str(berry_recording[0]), "-o", str(out), "--params-file", str(CONFIG),
                       "--params-file", str(mie))
    assert result.returncode == 2 and result.stderr.startswith("calibrate: fit_sky_model: "), result.stderr


def test_a_bag_without_orientation_is_refused_in_one_line(tmp_path):
    path = tmp_path / "still"
    bench.write_simulated_bag(path, bench.simulate(20), orientation=False)
    result = calibrate(str(path), "-o", str(tmp_path / "c.yaml"), "--params-file", str(CONFIG))
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "/head_orientation" in lines[0]
    assert not (tmp_path / "c.yaml").exists()


def test_bad_prior_and_missing_head_stop_with_exit_2(tmp_path, recording):
    result = calibrate(str(recording[0]), "-o", str(tmp_path / "c.yaml"), "--params-file", str(CONFIG),
                       "--prior", "tilt=1")
    assert result.returncode == 2 and "unknown kind 'tilt'" in result.stderr
    result = calibrate(str(recording[0]), "-o", str(tmp_path / "c.yaml"))
    assert result.returncode == 2 and "sensor_ids" in result.stderr


def _lab_bag(path: Path, truth, geometry: HeadGeometry, seed: int = 0) -> None:
    """One 360° sweep of a reference polarizer (d 0.98) over every sensor, 2 mV noise; the stage
    driver publishes JointState at 50 Hz, the head its voltages at 10 Hz."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header

    from polsun_common.bags import BagWriter
    from polsun_common.stamps import time_msg
    from polsun_core import calibration as cal
    from polsun_msgs.msg import SensorChannels, SensorVoltages

    rng = np.random.default_rng(seed)
    t0, seconds, rate = 1_700_000_000.0, 72.0, 10.0
    speed = 2 * np.pi / seconds
    with BagWriter(path) as writer:
        writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
        writer.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for k in range(int(seconds * 50) + 1):
            t = t0 + k / 50.0
            angle = np.angle(np.exp(1j * speed * (t - t0)))  # the driver reports (−π, π]
            stamp = round(t * 1e9)
            writer.write("/joint_states", stamp, serialize_message(JointState(
                header=Header(stamp=time_msg(stamp)), name=["stage"], position=[float(angle)])))
        for k in range(int(seconds * rate)):
            t = t0 + 0.01 + k / rate
            phi, _ = cf.StageLight(np.array([speed * (t - t0)]), geometry.size)(truth)
            u1, u2 = cal.forward(phi, np.full(phi.shape, 0.98), geometry, truth)
            u1 = u1[0] + rng.normal(0, 0.002, geometry.size)
            u2 = u2[0] + rng.normal(0, 0.002, geometry.size)
            stamp = round(t * 1e9)
            writer.write("/voltages", stamp, serialize_message(SensorVoltages(
                header=Header(stamp=time_msg(stamp)), cycle=k,
                sensors=[SensorChannels(sensor_id=sid, u1=float(a), u2=float(b), status=0)
                         for sid, a, b in zip(geometry.sensor_ids, u1, u2)])))


def test_lab_sweep_then_field_with_the_lab_kept(tmp_path, recording):
    from polsun_core.head_sim import HeadSimConfig, HeadSimulator

    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    # the head of the field recording: the same seed draws the same errors
    truth = HeadSimulator(HeadSimConfig(**ERRORS), geometry).errors
    _lab_bag(tmp_path / "lab", truth, geometry)
    lab = tmp_path / "lab.yaml"
    result = calibrate(str(tmp_path / "lab"), "-o", str(lab), "--params-file", str(CONFIG), "--mode", "lab")
    assert result.returncode == 0, result.stderr
    values = yaml.safe_load(lab.read_text())["/**"]["ros__parameters"]
    assert values["calibration_provenance"]["mode"] == "lab"
    # the fixture holds the housing: the polarizer angles in it, whatever its roll on the head
    want_offset = np.degrees(truth.polarizer_offset)
    want_alpha = np.degrees(geometry.unit_angle + truth.unit_angle)
    assert np.max(np.abs(np.asarray(values["polarizer_offset_deg"]) - want_offset)) <= 0.05
    assert np.max(np.abs(np.asarray(values["unit_angle_deg"]) - want_alpha)) <= 0.05
    np.testing.assert_allclose(values["channel_gain_u1"], 1 + truth.gain[:, 0], atol=3e-3)
    # the field fit with the lab's angles kept: now each roll is measurable, but the zenith
    # sensor's, which is its azimuth
    field = tmp_path / "field.yaml"
    result = calibrate(str(recording[0]), "-o", str(field), "--params-file", str(CONFIG),
                       "--prior-file", str(lab), "--keep-prior-file")
    assert result.returncode == 0, result.stderr
    fitted = yaml.safe_load(field.read_text())["/**"]["ros__parameters"]
    held = fitted["calibration_provenance"]["held"]
    assert [h.split(":")[0] for h in held] == ["roll[0]"]
    roll, sd = np.asarray(fitted["sensor_roll_deg"]), np.asarray(fitted["sensor_roll_deg_stddev"])
    assert np.all(np.abs(roll[1:] - np.degrees(truth.roll[1:])) < 3 * sd[1:] + 0.05)
    assert fitted["polarizer_offset_deg"] == values["polarizer_offset_deg"]  # kept


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory, recording):
    """The field recording's calibration, one fit for all worker processes (every worker's
    `recording` is the same simulation)."""
    def fit(out: Path) -> None:
        result = calibrate(str(recording[0]), "-o", str(out), "--params-file", str(CONFIG))
        assert result.returncode == 0, result.stderr
    return made_once(tmp_path_factory, "calibration.yaml", fit)


def test_calibration_file_round_trips_through_the_estimators_parameters(ros_context, calibration_file):
    from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS
    from polsun_estimator.estimator_node import EstimatorNode

    written = yaml.safe_load(calibration_file.read_text())["/**"]["ros__parameters"]
    node = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "--params-file", str(calibration_file)])
    try:
        names = [spec.name for spec in CALIBRATION_PARAMETERS] + [
            "mount_azimuth_deg", "mount_elevation_deg", "unit_angle_deg"]
        for name in names:
            assert list(node.get_parameter(name).value) == written[name], name
        assert list(node.get_parameter("sensor_ids").value) == written["calibration_sensor_ids"]
        # and the estimator it runs is the calibrated one, whose diagnostics go out as usual
        assert type(node._estimator).__name__ == "CalibratedEstimator"
        node._publish_diagnostics()
    finally:
        node.destroy_node()


def test_a_calibration_of_another_head_is_refused_in_one_line(tmp_path, calibration_file):
    document = yaml.safe_load(calibration_file.read_text())
    document["/**"]["ros__parameters"]["calibration_sensor_ids"] = [0, 1, 2, 3, 4, 9]
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(document))
    exe = Path(get_package_prefix("polsun_estimator")) / "lib" / "polsun_estimator" / "estimator"
    command = [str(exe), "--ros-args", "--params-file", str(CONFIG), "--params-file", str(other)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert "calibration_sensor_ids" in lines[0] and "[0, 1, 2, 3, 4, 9]" in lines[0]
    # a file of another size (5 sensors) likewise
    document["/**"]["ros__parameters"]["calibration_sensor_ids"] = [0, 1, 2, 3, 4]
    other.write_text(yaml.safe_dump(document))
    command = [str(exe), "--ros-args", "--params-file", str(CONFIG), "--params-file", str(other)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "calibration_sensor_ids" in result.stderr.strip().splitlines()[-1]


def test_process_bag_applies_the_calibration(tmp_path, recording, calibration_file):
    from polsun_estimator.process_bag import load_parameters, process_bag

    path, batch = recording
    plain = process_bag(path, tmp_path / "plain", *load_parameters([str(CONFIG)], []))
    calibrated = process_bag(path, tmp_path / "calibrated",
                             *load_parameters([str(CONFIG), str(calibration_file)], []))
    assert plain.cycles == calibrated.cycles == 1200

    def errors(out: Path) -> np.ndarray:
        from rclpy.serialization import deserialize_message

        from polsun_common.bags import BagReader
        from polsun_msgs.msg import SunEstimate

        with BagReader(out) as reader:
            msgs = [deserialize_message(d, SunEstimate) for *_, d in reader.messages(["/sun_estimate"])]
        s = np.array([[m.direction.x, m.direction.y, m.direction.z] for m in msgs])
        ok = np.array([m.status == 0 for m in msgs])
        return np.degrees(np.arccos(np.clip(np.sum(s[ok] * batch.sun_head[ok], axis=1), -1, 1)))

    before, after = errors(tmp_path / "plain"), errors(tmp_path / "calibrated")
    assert np.sqrt(np.mean(after**2)) < 0.6 * np.sqrt(np.mean(before**2))
