"""`ros2 run polsun_driver driver`: the sensor head's voltages on `voltages`, one message per
acquisition cycle, from SocketCAN (python-can), a recorded CAN log, or the simulated head.

A thin shell: parameters → a frame source, the DBC protocol and the cycle assembler (all pure
Python, in this package) → messages. Frames are read on a thread of their own, so a blocking
bus read never stalls the executor; the executor only runs the diagnostics timer.
"""
from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3, Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from polsun_common import diagnostics
from polsun_common.parameters import (
    HEAD_PARAMETERS,
    SITE_PARAMETERS,
    ConfigError,
    ParameterSpec,
    declare,
    read_only,
)
from polsun_common.runner import EXIT_BAD_CONFIG, main_of
from polsun_common.stamps import time_msg_from_seconds
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimulator
from polsun_core.sensor_model import RAIL_VOLTAGE
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.cycle_assembly import Cycle, CycleAssembler
from polsun_driver.errors import LogCorrupted, SourceError, SourceMisconfigured
from polsun_driver.simulated_head import SIM_PARAMETERS, SimulatedHead, sim_config
from polsun_driver.sources import SOURCES, FrameSource, open_source
from polsun_msgs.msg import SensorChannels, SensorVoltages

NODE_NAME = "polsun_driver"
UINT32 = 2**32
RECV_TIMEOUT_S = 0.05
EXIT_SOURCE_FAILED = 1
# After a finite source ends, reliable subscribers get this long to take the last cycles.
END_LINGER_S = 1.0

DRIVER_PARAMETERS = (
    ParameterSpec("source", Parameter.Type.STRING, "can, log or sim.", default="sim",
                  read_only=True),
    ParameterSpec("dbc_file", Parameter.Type.STRING,
                  "The head's CAN protocol; empty = the installed config/polsun.dbc.",
                  default="", read_only=True),
    ParameterSpec("can_interface", Parameter.Type.STRING,
                  "python-can interface (socketcan, virtual, ...).", default="socketcan",
                  read_only=True),
    ParameterSpec("can_channel", Parameter.Type.STRING, "CAN channel.", default="can0",
                  read_only=True),
    ParameterSpec("can_bitrate", Parameter.Type.INTEGER,
                  "bit/s; 0 = leave the interface's setting.", default=0, read_only=True,
                  integer_range=(0, 8_000_000)),
    ParameterSpec("log_file", Parameter.Type.STRING,
                  "Recorded CAN log (candump .log, .asc, .blf) for source log.", default="",
                  read_only=True),
    ParameterSpec("playback_rate", Parameter.Type.DOUBLE,
                  "Log and sim pacing: 1.0 = real time, 0 = as fast as possible.",
                  default=1.0, read_only=True, floating_range=(0.0, 1000.0)),
    ParameterSpec("use_bus_time", Parameter.Type.BOOL,
                  "Stamp = the frames' own timestamp (else the node clock, honouring "
                  "use_sim_time).", default=True, read_only=True),
    ParameterSpec("cycle_timeout", Parameter.Type.DOUBLE,
                  "s: a cycle is published after this with the missing sensors marked.",
                  default=0.05, read_only=True, floating_range=(0.0001, 10.0)),
    ParameterSpec("reconnect_max_backoff_s", Parameter.Type.DOUBLE,
                  "s: longest wait between attempts to reopen a failed bus.", default=10.0,
                  read_only=True, floating_range=(0.01, 600.0)),
    ParameterSpec("world_frame_id", Parameter.Type.STRING,
                  "Fixed frame of head_orientation (ENU).", default="enu", read_only=True),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)

def installed_dbc() -> str:
    try:
        return str(Path(get_package_share_directory("polsun_driver")) / "config" / "polsun.dbc")
    except PackageNotFoundError:
        return str(Path(__file__).resolve().parents[1] / "config" / "polsun.dbc")


class DriverNode(Node):
    def __init__(self, voltages_listener: Callable[[SensorVoltages], None] | None = None,
                 **kwargs) -> None:
        """`voltages_listener`, when given, gets each cycle's message on the frame thread before
        it is published: the composed head's estimator, spared a trip through DDS."""
        super().__init__(NODE_NAME, **kwargs)
        self._voltages_listener = voltages_listener
        # The simulator reads the head's noise once: read-only here, tunable in the estimator.
        head = declare(self, read_only(HEAD_PARAMETERS))
        self._values = declare(self, DRIVER_PARAMETERS)
        values = self._values
        if values["source"] not in SOURCES:
            raise ConfigError(f"parameter 'source': unknown source {values['source']!r}; "
                              f"choose one of {sorted(SOURCES)}")
        self._frame_id = head["frame_id"]
        geometry = HeadGeometry.from_degrees(
            head["sensor_ids"], head["mount_azimuth_deg"], head["mount_elevation_deg"],
            head["unit_angle_deg"])
        dbc = values["dbc_file"] or installed_dbc()
        if not Path(dbc).is_file():
            raise ConfigError(f"parameter 'dbc_file': no such file {dbc}")
        self._protocol = HeadProtocol.from_dbc(dbc, rail_voltage=RAIL_VOLTAGE)
        unknown = sorted(set(geometry.sensor_ids) - set(self._protocol.sensor_ids))
        if unknown:
            raise ConfigError(f"parameter 'sensor_ids': {unknown} have no frame in {dbc}")
        self._sensor_ids = geometry.sensor_ids
        self._assembler = CycleAssembler(self._sensor_ids, values["cycle_timeout"])
        self._lock = threading.Lock()

        self._simulated: SimulatedHead | None = None
        self._publish_clock = False
        if values["source"] == "sim":
            sim_values = {**head, **declare(self, SITE_PARAMETERS),
                          **declare(self, SIM_PARAMETERS)}
            simulator = HeadSimulator(sim_config(sim_values), geometry)
            live = not sim_values["sim_start_time"] and values["playback_rate"] == 1.0
            self._simulated = SimulatedHead(simulator, sim_values["sim_duration_s"], live)
            self._publish_clock = sim_values["publish_clock"]
            self._source_params = {"step": self._simulated, "wall_clock": live,
                                   "playback_rate": values["playback_rate"]}
        elif values["source"] == "log":
            if not Path(values["log_file"]).is_file():
                raise ConfigError(f"parameter 'log_file': no such file {values['log_file']!r}")
            self._source_params = {"path": values["log_file"],
                                   "playback_rate": values["playback_rate"]}
        else:
            self._source_params = {"interface": values["can_interface"],
                                   "channel": values["can_channel"],
                                   "bitrate": values["can_bitrate"] or None}

        self._voltages_pub = self.create_publisher(SensorVoltages, "voltages", 10)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        if self._simulated is not None:
            self._truth_pub = self.create_publisher(Vector3Stamped, "sun_vector_truth", 10)
            self._orientation_pub = self.create_publisher(
                QuaternionStamped, "head_orientation", 10)
        if self._publish_clock:
            self._clock_pub = self.create_publisher(Clock, "/clock", 10)

        self.exit_code = 0
        self._bus_state = "opening"
        self._cycles_published = 0
        self._frames_at_last_report = 0
        self._last_report = time.monotonic()
        self._stop = threading.Event()
        # Opened here, so a source that cannot start at all is reported before spinning.
        self._source: FrameSource | None = self._open_source()
        self._reader = threading.Thread(target=self._read_frames, name="polsun_can_reader",
                                        daemon=True)
        self._reader.start()
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics)
        self.get_logger().info(
            f"reading {len(self._sensor_ids)} sensors from source '{values['source']}'")

    # -- the frame thread ---------------------------------------------------------------------
    def _open_source(self) -> FrameSource | None:
        try:
            source = open_source(self._values["source"], self._protocol, **self._source_params)
        except SourceMisconfigured as error:
            raise ConfigError(f"parameter '{error.parameter}' "
                              f"({self._values[error.parameter]!r}): {error}") from None
        except SourceError as error:
            if self._values["source"] != "can":
                raise ConfigError(f"parameter 'source' ({self._values['source']}): {error}") \
                    from None
            self._report_bus_error(error)
            return None
        self._bus_state = "ok"
        return source

    def _report_bus_error(self, error: Exception) -> None:
        if not self._bus_state.startswith("error"):
            # Logged once per outage; diagnostics carry it for as long as it lasts.
            self.get_logger().error(f"{error}; reconnecting with back-off")
        self._bus_state = f"error: {error}"

    def _read_frames(self) -> None:
        try:
            self._read_until_stopped()
        except ConfigError as error:  # a reopened bus that can never work as configured
            self._finish(str(error), EXIT_BAD_CONFIG)
        except Exception:  # noqa: BLE001 - a bug in the reader must stop the node loudly
            if self._stop.is_set() or not self.context.ok():
                return  # shutting down: a publish into the closed context fails, as it may
            # A bug, not bad input: say so loudly and stop, never hang silently.
            self.get_logger().fatal(f"frame reader crashed:\n{traceback.format_exc()}")
            self.exit_code = EXIT_SOURCE_FAILED
            self.context.try_shutdown()

    def _read_until_stopped(self) -> None:
        backoff = 0.1
        while not self._stop.is_set():
            if self._source is None:
                if self._stop.wait(backoff):
                    break
                backoff = min(2 * backoff, self._values["reconnect_max_backoff_s"])
                self._source = self._open_source()
                if self._source is not None:
                    self.get_logger().info("bus is back")
                continue
            try:
                finished = self._read_once(self._source)
            except LogCorrupted as error:
                self._finish(f"{error}", EXIT_SOURCE_FAILED)
                return
            except SourceError as error:
                self._source.close()
                self._source = None
                self._report_bus_error(error)
                continue
            backoff = 0.1
            if finished:
                self._finish(f"end of {self._values['source']} source", 0)
                return

    def _read_once(self, source: FrameSource) -> bool:
        """Read one frame (or time out) and publish what it completes; True at the end."""
        frame = source.recv(RECV_TIMEOUT_S)
        with self._lock:
            cycles = [] if frame is None else self._assembler.push(self._protocol.decode(frame))
            cycles += self._assembler.poll(source.now())
            if source.finished:
                cycles += self._assembler.flush()
        for cycle in cycles:
            self._publish_cycle(cycle)
        return source.finished

    def _finish(self, reason: str, exit_code: int) -> None:
        with self._lock:
            cycles = self._assembler.flush()
        for cycle in cycles:
            self._publish_cycle(cycle)
        log = self.get_logger().error if exit_code else self.get_logger().info
        log(f"{reason}; {self._cycles_published} cycles published, stopping")
        self._bus_state = "finished" if exit_code == 0 else f"error: {reason}"
        self.exit_code = exit_code
        self._publish_diagnostics()
        if not self._stop.wait(END_LINGER_S):
            self.context.try_shutdown()

    # -- outputs ------------------------------------------------------------------------------
    def _publish_cycle(self, cycle: Cycle) -> None:
        if self._values["use_bus_time"]:
            stamp = time_msg_from_seconds(cycle.stamp)
        else:
            stamp = self.get_clock().now().to_msg()
        header = Header(stamp=stamp, frame_id=self._frame_id)
        if self._publish_clock:
            self._clock_pub.publish(Clock(clock=time_msg_from_seconds(cycle.stamp)))
        # The head's attitude before its voltages, so an estimator fusing epochs has it in hand;
        # like the truth, not built when nobody listens (at 1 kHz it costs).
        truth = None if self._simulated is None else self._simulated.truth(cycle.stamp)
        if truth is not None and self._orientation_pub.get_subscription_count():
            q = truth.attitude
            self._orientation_pub.publish(QuaternionStamped(
                header=Header(stamp=stamp, frame_id=self._values["world_frame_id"]),
                quaternion=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                      w=float(q[3]))))
        voltages = SensorVoltages(
            header=header, cycle=cycle.number % UINT32,
            sensors=[SensorChannels(sensor_id=c.sensor_id, u1=c.u1, u2=c.u2, status=int(c.status))
                     for c in cycle.channels])
        if self._voltages_listener is not None:
            self._voltages_listener(voltages)
        self._voltages_pub.publish(voltages)
        self._cycles_published += 1
        # The truth is for tests and demos.
        if truth is not None and self._truth_pub.get_subscription_count():
            s = truth.sun_head
            self._truth_pub.publish(Vector3Stamped(
                header=header, vector=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2]))))

    def _publish_diagnostics(self) -> None:
        with self._lock:
            stats = self._assembler.stats()
        now = time.monotonic()
        elapsed = now - self._last_report
        fps = (stats["received"] - self._frames_at_last_report) / elapsed if elapsed > 0 else 0.0
        self._last_report, self._frames_at_last_report = now, stats["received"]
        if self._bus_state.startswith("error"):
            level, message = diagnostics.ERROR, self._bus_state
        elif stats["rejected_total"] or stats["cycles_timed_out"]:
            level, message = diagnostics.WARN, "frames rejected or sensors missing"
        else:
            level, message = diagnostics.OK, self._bus_state
        values = {"source": self._values["source"], "bus_state": self._bus_state,
                  "frames_per_second": f"{fps:.1f}", "frames_received": stats["received"],
                  "frames_accepted": stats["accepted"],
                  "frames_rejected": stats["rejected_total"],
                  "cycles_published": self._cycles_published,
                  "cycles_complete": stats["cycles_complete"],
                  "cycles_timed_out": stats["cycles_timed_out"]}
        values.update({f"rejected.{reason}": n for reason, n in sorted(stats["rejected"].items())})
        for sensor, counts in sorted(stats["per_sensor"].items()):
            values.update({f"sensor_{sensor}.{status}": n for status, n in sorted(counts.items())})
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=self.get_clock().now().to_msg()),
            [diagnostics.status(f"{self.get_name()}: sensor head", self._frame_id, level,
                                message, values)]))

    def close(self) -> None:
        self._stop.set()
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        if self._source is not None:
            self._source.close()
            self._source = None


main = main_of(NODE_NAME, DriverNode)
