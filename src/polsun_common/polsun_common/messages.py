"""The estimator's and the compass's outputs as messages, built in one place for the live nodes
and process_bag, so the two publish equal messages for equal input.

Every number that leaves a node is finite: a navigation stack that fuses a NaN is poisoned by
it. What a cycle did not estimate or a sensor did not measure is published as REP-145 marks
it, as not reported: an INSUFFICIENT estimate has a zero direction and angles, −1 as its
covariance's first element, its stddevs and its χ²; a DEGENERATE one, whose covariance is
unbounded, −1 as the covariance's first element and its stddevs; a sensor without a
measurement has angle 0, −1 as its angle's stddev and its degree, and a zero E-vector (the msg
files say the same). An estimate whose direction or angles are not finite fails its check
(`publishable`) and is not published.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from geometry_msgs.msg import Quaternion, Vector3, Vector3Stamped
from sensor_msgs.msg import Imu
from std_msgs.msg import Header

from polsun_common import cdr
from polsun_common.inputs import finite
from polsun_core.geometry import quaternion_from_matrix, rotation_from_ypr
from polsun_core.head import EstimateStatus
from polsun_core.heading import Heading, Tilt
from polsun_core.pipeline import BatchEstimate, Estimate, SensorMeasurement
from polsun_msgs.msg import PolarizationArray, PolarizationMeasurement, SunEstimate

NOT_REPORTED = -1.0
"""REP-145's mark of a value a message does not report (a covariance's first element)."""
NOT_REPORTED_COVARIANCE = (NOT_REPORTED,) + (0.0,) * 8
_INSUFFICIENT = int(EstimateStatus.INSUFFICIENT)


class SunEstimateFields(NamedTuple):
    """The numbers of a SunEstimate as published."""

    direction: list[float]
    covariance: list[float]
    azimuth: float
    elevation: float
    azimuth_stddev: float
    elevation_stddev: float
    chi2: float

    def publishable(self) -> bool:
        return finite(self.direction) and finite(self[2:4])


class MeasurementFields(NamedTuple):
    """The numbers of one PolarizationMeasurement as published."""

    angle: float
    angle_stddev: float
    degree: float
    e_vector: tuple[float, float, float]


def sun_estimate_fields(estimate: Estimate) -> SunEstimateFields:
    if estimate.status == _INSUFFICIENT:
        return SunEstimateFields([0.0, 0.0, 0.0], list(NOT_REPORTED_COVARIANCE), 0.0, 0.0,
                                 NOT_REPORTED, NOT_REPORTED, NOT_REPORTED)
    covariance = estimate.covariance.ravel().tolist()
    bounded = finite(covariance)
    az_sd, el_sd, chi2 = estimate.azimuth_stddev, estimate.elevation_stddev, estimate.chi2
    return SunEstimateFields(
        estimate.direction.tolist(), covariance if bounded else list(NOT_REPORTED_COVARIANCE),
        estimate.azimuth, estimate.elevation,
        az_sd if bounded and math.isfinite(az_sd) else NOT_REPORTED,
        el_sd if bounded and math.isfinite(el_sd) else NOT_REPORTED,
        chi2 if math.isfinite(chi2) else NOT_REPORTED)


def measurement_fields(m: SensorMeasurement) -> MeasurementFields:
    e = m.e_vector
    measured = finite((m.phi, m.phi_stddev))
    return MeasurementFields(
        m.phi if measured else 0.0, m.phi_stddev if measured else NOT_REPORTED,
        m.degree if finite((m.degree,)) else NOT_REPORTED,
        (float(e[0]), float(e[1]), float(e[2])) if finite(e) else (0.0, 0.0, 0.0))


def batch_fields(batch: BatchEstimate) -> dict[str, np.ndarray]:
    """`sun_estimate_fields` and `measurement_fields` of every cycle of a batch, as arrays named
    as cdr.encode_sun_estimates and encode_polarization take them, and `publishable` (N,)."""
    out = batch.status != _INSUFFICIENT
    bounded = out & np.all(np.isfinite(batch.covariance), axis=-1)
    measured = np.isfinite(batch.phi) & np.isfinite(batch.phi_stddev)
    fields = {
        "direction": np.where(out[:, None], batch.direction, 0.0),
        "covariance": np.where(bounded[:, None], batch.covariance, np.asarray(NOT_REPORTED_COVARIANCE)),
        "azimuth": np.where(out, batch.azimuth, 0.0),
        "elevation": np.where(out, batch.elevation, 0.0),
        "azimuth_stddev": np.where(bounded & np.isfinite(batch.azimuth_stddev), batch.azimuth_stddev,
                                   NOT_REPORTED),
        "elevation_stddev": np.where(bounded & np.isfinite(batch.elevation_stddev),
                                     batch.elevation_stddev, NOT_REPORTED),
        "chi2": np.where(out & np.isfinite(batch.chi2), batch.chi2, NOT_REPORTED),
        "angle": np.where(measured, batch.phi, 0.0),
        "angle_stddev": np.where(measured, batch.phi_stddev, NOT_REPORTED),
        "degree": np.where(np.isfinite(batch.degree), batch.degree, NOT_REPORTED),
        "e_vector": np.where(np.all(np.isfinite(batch.e_vector), axis=-1, keepdims=True),
                             batch.e_vector, 0.0)}
    fields["publishable"] = np.all(np.isfinite(fields["direction"]), axis=-1) & np.isfinite(
        fields["azimuth"]) & np.isfinite(fields["elevation"])
    return fields


def estimate_messages(estimate: Estimate, header: Header, with_polarization: bool = True
                      ) -> tuple[PolarizationArray | None, SunEstimate | None, Vector3Stamped | None]:
    """The outputs of one cycle: polarization (None unless asked for, it is the costliest to
    build), sun_estimate (None if it fails its check), and sun_vector (None unless the status
    is OK: only a vector the estimator stands behind goes to consumers of the plain vector)."""
    polarization = polarization_message(estimate, header) if with_polarization else None
    fields = sun_estimate_fields(estimate)
    if not fields.publishable():
        return polarization, None, None
    x, y, z = fields.direction
    direction = Vector3(x=x, y=y, z=z)
    sun_estimate = SunEstimate(
        header=header, direction=direction, covariance=fields.covariance,
        azimuth=fields.azimuth, elevation=fields.elevation,
        azimuth_stddev=fields.azimuth_stddev, elevation_stddev=fields.elevation_stddev,
        sensors_used=[m.sensor_id for m in estimate.measurements if m.used],
        solver=estimate.solver, status=estimate.status, chi2=fields.chi2)
    sun_vector = (Vector3Stamped(header=header, vector=direction)
                  if estimate.status == EstimateStatus.OK else None)
    return polarization, sun_estimate, sun_vector


def polarization_message(estimate: Estimate, header: Header) -> PolarizationArray:
    """What each sensor saw of the sky in this cycle."""
    measurements = []
    for m in estimate.measurements:
        angle, stddev, degree, (x, y, z) = measurement_fields(m)
        measurements.append(PolarizationMeasurement(
            sensor_id=m.sensor_id, angle=angle, angle_stddev=stddev, degree=degree,
            e_vector=Vector3(x=x, y=y, z=z), used=m.used))
    return PolarizationArray(header=header, measurements=measurements)


def estimate_cdr(estimate: Estimate, sec: int, nanosec: int, frame_id: str
                 ) -> tuple[bytes | None, bytes | None]:
    """sun_estimate and sun_vector of `estimate_messages`, as the CDR bytes rclpy would
    serialize them to, packed directly (cdr.pack_*): what the live node publishes, at a tenth
    of the cost of building and serializing the messages."""
    fields = sun_estimate_fields(estimate)
    if not fields.publishable():
        return None, None
    sun_estimate = cdr.pack_sun_estimate(
        sec, nanosec, frame_id, fields.direction, fields.covariance, fields.azimuth,
        fields.elevation, fields.azimuth_stddev, fields.elevation_stddev,
        [m.sensor_id for m in estimate.measurements if m.used], estimate.solver, estimate.status,
        fields.chi2)
    sun_vector = (cdr.pack_vector3_stamped(sec, nanosec, frame_id, fields.direction)
                  if estimate.status == EstimateStatus.OK else None)
    return sun_estimate, sun_vector


def heading_message(header: Header, heading: Heading, tilt: Tilt) -> Imu | None:
    """The compass's sensor_msgs/Imu: the attitude Rz(yaw) Ry(pitch) Rx(roll) with the (roll,
    pitch, yaw) covariance; angular velocity and acceleration not reported (REP-145). None when
    a number of it is not finite (it is then not published)."""
    yaw, roll, pitch = float(heading.yaw), float(tilt.roll), float(tilt.pitch)
    q = [float(c) for c in quaternion_from_matrix(rotation_from_ypr(yaw, pitch, roll))]
    covariance = [float(c) for c in np.asarray(heading.covariance).ravel()]
    if not (finite(q) and finite(covariance) and float(heading.yaw_variance) >= 0.0):
        return None
    return Imu(header=header, orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
               orientation_covariance=covariance,
               angular_velocity_covariance=list(NOT_REPORTED_COVARIANCE),
               linear_acceleration_covariance=list(NOT_REPORTED_COVARIANCE))
