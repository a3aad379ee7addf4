"""`ros2 run polsun_driver driver`: the sensor head's voltages on `voltages`, one message per
acquisition cycle, from SocketCAN (python-can), a recorded CAN log, or the simulated head.

A thin shell: parameters → a frame source, the DBC protocol and the cycle assembler (all pure
Python, in this package) → messages. Frames are read on a thread of their own, so a blocking
bus read never stalls the executor; the executor only runs the diagnostics timer. `voltages`
goes out as the CDR bytes rclpy would serialize, packed straight from the cycle
(`cdr.pack_voltages`), and only while someone subscribes.
"""
from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3, Vector3Stamped
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from polsun_common import cdr, diagnostics
from polsun_common.parameters import (
    HEAD_PARAMETERS,
    SITE_PARAMETERS,
    ConfigError,
    ParameterSpec,
    declare,
    listed_options,
    read_only,
)
from polsun_common.runner import EXIT_BAD_CONFIG, destroyed_on_failure, main_of
from polsun_common.stamps import NS_PER_S, time_msg_from_seconds
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimulator
from polsun_core.sensor_model import RAIL_VOLTAGE
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.cycle_assembly import Cycle, CycleAssembler
from polsun_driver.errors import LogCorrupted, SourceError, SourceMisconfigured
from polsun_driver.simulated_head import SIM_PARAMETERS, SimulatedHead, sim_config
from polsun_driver.sources import SOURCES, FrameSource, open_source
from polsun_msgs.msg import SensorVoltages

NODE_NAME = "polsun_driver"
UINT32 = 2**32
RECV_TIMEOUT_S = 0.05
EXIT_SOURCE_FAILED = 1
# After a finite source ends, reliable subscribers get this long to take the last cycles.
END_LINGER_S = 1.0

DRIVER_PARAMETERS = (
    ParameterSpec("autostart", Parameter.Type.BOOL,
                  "Configure and activate at start-up; false = wait in the unconfigured state "
                  "for `ros2 lifecycle set`.", default=True, read_only=True),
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


class DriverNode(LifecycleNode):
    """A managed node, as hardware drivers in ROS 2 are (`ros2 lifecycle set /polsun_driver
    TRANSITION`): configure validates the parameters and opens the bus, the log or the
    simulator; activate starts reading and publishing; deactivate stops publishing, while the
    source stays open and is still read (its cycles counted and dropped); cleanup closes it;
    shutdown works from any state. With `autostart` (the default) it configures and
    activates itself at start-up, as `ros2 run` users expect, and a bad parameter ends the
    process with exit 2."""

    @destroyed_on_failure
    def __init__(self, voltages_listener: Callable[[cdr.Voltages], None] | None = None,
                 **kwargs: Any) -> None:
        """`voltages_listener`, when given, gets each cycle's voltages on the frame thread before
        they are published (while active), as plain values: the composed head's estimator,
        spared a trip through DDS and any message building or parsing."""
        super().__init__(NODE_NAME, **listed_options(kwargs))
        self._voltages_listener = voltages_listener
        # The simulator reads the head's noise once: read-only here, tunable in the estimator.
        self._head = declare(self, read_only(HEAD_PARAMETERS))
        self._values = declare(self, DRIVER_PARAMETERS)
        self._sim_values = ({**self._head, **declare(self, SITE_PARAMETERS),
                             **declare(self, SIM_PARAMETERS)}
                            if self._values["source"] == "sim" else {})
        self._frame_id = self._head["frame_id"]
        # Reported on /diagnostics in every state, so an unconfigured driver says so.
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(self._values["diagnostics_period_s"], self._publish_diagnostics)
        self.exit_code = 0
        self._lock = threading.Lock()
        self._active = threading.Event()
        self._configured = False
        self._simulated: SimulatedHead | None = None
        self._source: FrameSource | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._lifecycle_publishers: list[LifecyclePublisher] = []
        self._failure: BaseException | None = None
        self._autostarting = self._values["autostart"]
        if self._autostarting:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise self._failure or RuntimeError("configure failed")
            self._autostarting = False
            self.trigger_activate()

    # -- lifecycle transitions ----------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as error:  # noqa: BLE001 - rclpy would turn it into a silent ERROR
            self._failure = error
            # ValueError: polsun_core's validation of the simulator's settings.
            if isinstance(error, ValueError):
                if not self._autostarting:  # at start-up the runner prints it, once
                    self.get_logger().error(f"configure failed: {error}")
                return TransitionCallbackReturn.FAILURE
            self.get_logger().fatal(f"configure failed:\n{traceback.format_exc()}")
            return TransitionCallbackReturn.ERROR
        self.get_logger().info(
            f"reading {len(self._sensor_ids)} sensors from source '{self._values['source']}'")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        self._active.set()
        if self._reader is None:
            # Reading starts with the first activation, so no cycle of a log or a simulated
            # run goes unpublished; from then on the source is read in every state until
            # cleanup, so a bus is drained and a log or the simulator keeps its pace.
            self._reader = threading.Thread(target=self._read_frames, name="polsun_can_reader",
                                            daemon=True)
            self._reader.start()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active.clear()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        """Validate the parameters, open the source and make the publishers; ConfigError
        names a bad parameter."""
        values = self._values
        if values["source"] not in SOURCES:
            raise ConfigError(f"parameter 'source': unknown source {values['source']!r}; "
                              f"choose one of {sorted(SOURCES)}")
        head = self._head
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

        self._simulated = None
        self._publish_clock = False
        if values["source"] == "sim":
            sim_values = self._sim_values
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
        self._bus_state = "opening"
        # Opened here, so a source that cannot start at all fails the configure transition.
        self._source = self._open_source()

        # Lifecycle publishers publish only while the node is active.
        self._voltages_pub = self._publisher(SensorVoltages, "voltages")
        if self._simulated is not None:
            self._truth_pub = self._publisher(Vector3Stamped, "sun_vector_truth")
            self._orientation_pub = self._publisher(QuaternionStamped, "head_orientation")
        if self._publish_clock:
            self._clock_pub = self._publisher(Clock, "/clock")
        self._cycles_published = 0
        self._cycles_inactive = 0
        self._frames_at_last_report = 0
        self._last_report = time.monotonic()
        self._stop = threading.Event()
        self._configured = True

    def _publisher(self, msg_type: Any, topic: str) -> LifecyclePublisher:
        publisher = self.create_lifecycle_publisher(msg_type, topic, 10)
        self._lifecycle_publishers.append(publisher)
        return publisher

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
        if not self._active.is_set():
            # Inactive: the source is read and drained, its cycles counted and dropped.
            self._cycles_inactive += 1
            return
        # Split as time_msg_from_seconds and Time.to_msg split them.
        sec, nanosec = divmod(round(cycle.stamp * NS_PER_S) if self._values["use_bus_time"]
                              else self.get_clock().now().nanoseconds, NS_PER_S)
        if self._publish_clock:
            self._clock_pub.publish(Clock(clock=time_msg_from_seconds(cycle.stamp)))
        # The head's attitude before its voltages, so an estimator fusing epochs has it in hand;
        # like the truth, not looked up when nobody listens (at 1 kHz it costs). Both are asked
        # of rmw each cycle, as `voltages` below: an estimator waits for the attitude, and a
        # test or a demo for the truth of every cycle, from the moment DDS has matched them
        # (polsun_common.listening would wait for the executor to take the matched event).
        simulated = self._simulated
        orientation_wanted = simulated is not None and self._orientation_pub.get_subscription_count() > 0
        truth_wanted = simulated is not None and self._truth_pub.get_subscription_count() > 0
        truth = (simulated.truth(cycle.stamp)
                 if simulated is not None and (orientation_wanted or truth_wanted) else None)
        if truth is not None and orientation_wanted:
            q = truth.attitude
            self._orientation_pub.publish(QuaternionStamped(
                header=Header(stamp=Time(sec=sec, nanosec=nanosec),
                              frame_id=self._values["world_frame_id"]),
                quaternion=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                      w=float(q[3]))))
        voltages = cdr.Voltages(sec, nanosec, self._frame_id, cycle.number % UINT32,
                                cycle.sensor_ids, cycle.u1, cycle.u2, cycle.status)
        if self._voltages_listener is not None:
            self._voltages_listener(voltages)
        # Packed only for a matched subscriber (the separate estimator, a recorder, a monitor):
        # DDS would deliver the bytes to nobody else.
        if self._voltages_pub.get_subscription_count():
            self._voltages_pub.publish(cdr.pack_voltages(voltages))
        self._cycles_published += 1
        # The truth is for tests and demos.
        if truth is not None and truth_wanted:
            s = truth.sun_head
            self._truth_pub.publish(Vector3Stamped(
                header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=self._frame_id),
                vector=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2]))))

    def _publish_diagnostics(self) -> None:
        state = ("unconfigured" if not self._configured
                 else "active" if self._active.is_set() else "inactive")
        if not self._configured:
            self._diagnostics_pub.publish(diagnostics.array(
                Header(stamp=self.get_clock().now().to_msg()),
                [diagnostics.status(f"{self.get_name()}: sensor head", self._frame_id,
                                    diagnostics.WARN, state, {"lifecycle_state": state})]))
            return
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
        values = {"lifecycle_state": state, "cycles_dropped_inactive": self._cycles_inactive,
                  "source": self._values["source"], "bus_state": self._bus_state,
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

    def destroy_node(self) -> None:
        super().destroy_node()
        # rclpy's LifecycleNode leaves its state machine, which holds the node and owns the
        # lifecycle services, to the garbage collector: until then the node stays in the graph,
        # a ghost `/polsun_driver` whose get_state answers discovery but no request. A
        # `ros2 lifecycle get` that picks it waits forever (seen in the CLI tests).
        self._state_machine.destroy_when_not_in_use()

    def close(self) -> None:
        """Stop reading, close the source and drop the publishers (cleanup, shutdown, and the
        runner's end); the node is unconfigured after it."""
        self._active.clear()
        self._stop.set()
        if self._reader is not None and self._reader.is_alive() \
                and self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        self._reader = None
        if self._source is not None:
            self._source.close()
            self._source = None
        for publisher in self._lifecycle_publishers:
            self.destroy_lifecycle_publisher(publisher)
        self._lifecycle_publishers.clear()
        self._configured = False


main = main_of(NODE_NAME, DriverNode)
