"""The estimator's outputs as messages, built in one place for the live node and process_bag,
so the two publish equal messages for equal input."""
from __future__ import annotations

from geometry_msgs.msg import Vector3, Vector3Stamped
from std_msgs.msg import Header

from polsun_common import cdr
from polsun_core.head import EstimateStatus
from polsun_core.pipeline import Estimate
from polsun_msgs.msg import PolarizationArray, PolarizationMeasurement, SunEstimate


def estimate_messages(estimate: Estimate, header: Header, with_polarization: bool = True
                      ) -> tuple[PolarizationArray | None, SunEstimate, Vector3Stamped | None]:
    """The outputs of one cycle: polarization (None unless asked for, it is the costliest to
    build), sun_estimate, and sun_vector (None unless the status is OK: only a vector the
    estimator stands behind goes to consumers of the plain vector)."""
    polarization = polarization_message(estimate, header) if with_polarization else None
    direction = Vector3(x=float(estimate.direction[0]), y=float(estimate.direction[1]),
                        z=float(estimate.direction[2]))
    sun_estimate = SunEstimate(
        header=header, direction=direction,
        covariance=[float(c) for c in estimate.covariance],
        azimuth=estimate.azimuth, elevation=estimate.elevation,
        azimuth_stddev=estimate.azimuth_stddev, elevation_stddev=estimate.elevation_stddev,
        sensors_used=[m.sensor_id for m in estimate.measurements if m.used],
        solver=estimate.solver, status=estimate.status, chi2=estimate.chi2)
    sun_vector = (Vector3Stamped(header=header, vector=direction)
                  if estimate.status == EstimateStatus.OK else None)
    return polarization, sun_estimate, sun_vector


def polarization_message(estimate: Estimate, header: Header) -> PolarizationArray:
    """What each sensor saw of the sky in this cycle."""
    return PolarizationArray(header=header, measurements=[
        PolarizationMeasurement(
            sensor_id=m.sensor_id, angle=m.phi, angle_stddev=m.phi_stddev, degree=m.degree,
            e_vector=Vector3(x=m.e_vector[0], y=m.e_vector[1], z=m.e_vector[2]), used=m.used)
        for m in estimate.measurements])


def estimate_cdr(estimate: Estimate, sec: int, nanosec: int, frame_id: str
                 ) -> tuple[bytes, bytes | None]:
    """sun_estimate and sun_vector (None unless OK) of `estimate_messages`, as the CDR bytes
    rclpy would serialize them to, packed directly (cdr.pack_*): what the live node publishes,
    at a tenth of the cost of building and serializing the messages."""
    direction = estimate.direction.tolist()
    sun_estimate = cdr.pack_sun_estimate(
        sec, nanosec, frame_id, direction, estimate.covariance.ravel().tolist(), estimate.azimuth,
        estimate.elevation, estimate.azimuth_stddev, estimate.elevation_stddev,
        [m.sensor_id for m in estimate.measurements if m.used], estimate.solver, estimate.status,
        estimate.chi2)
    sun_vector = (cdr.pack_vector3_stamped(sec, nanosec, frame_id, direction)
                  if estimate.status == EstimateStatus.OK else None)
    return sun_estimate, sun_vector
