"""Message <-> numpy conversion: the one module where ROS messages meet optcar_core arrays.

Nodes call only these functions; nothing else under ``optcar_ros`` touches message fields. The
topics and layouts are fixed by the stack's topic table (README, "ROS"):

- a *stamp* is float seconds (the node's clock, sim time under ``use_sim_time``) or a
  ``builtin_interfaces/Time``, which is copied unchanged (no float rounding);
- a *state* is the float64 13-D ``[px py pz qx qy qz qw vx vy vz wx wy wz]`` of
  ``optcar_core.state`` (quaternion in ROS order, body-frame velocities);
- an *action* is ``[v_cmd, steer]`` (m/s, rad), carried by a JointState with joints
  ``"drive"`` (``velocity``) and ``"steering"`` (``position``);
- a *packed history* is the ``(n+1, 15)`` array of ``/optcar/history``: rows ``s_{t-n} .. s_{t-1}``
  each with the action applied in it, then the current ``s_t`` with zero action fields.

A message that does not fit raises ``ConversionError`` naming the topic and the field.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Mapping
from typing import NamedTuple, TypeAlias

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped
from nav_msgs.msg import Odometry, Path as PathMsg
from sensor_msgs.msg import JointState, Joy
from std_msgs.msg import Float32, Float32MultiArray, Header, MultiArrayDimension, MultiArrayLayout, String
from visualization_msgs.msg import Marker, MarkerArray

from optcar_core.stack.history import FIELDS as HISTORY_FIELDS, parse_step_label, step_label
from optcar_core.stack.odometry import OdomSample
from optcar_core.state import FIELDS, QUAT, STATE_DIM

__all__ = [
    "ConversionError",
    "Stamp",
    "CMD_JOINTS",
    "PWM_JOINTS",
    "HISTORY_FIELDS",
    "HISTORY_WIDTH",
    "DIAGNOSTIC_LEVELS",
    "DiagnosticEntry",
    "time_to_seconds",
    "seconds_to_time",
    "time_to_ns",
    "ns_to_time",
    "odometry_to_sample",
    "odometry_from_cdr",
    "state_to_odometry",
    "command_to_message",
    "message_to_command",
    "pulses_to_message",
    "message_to_pulses",
    "history_to_message",
    "message_to_history",
    "path_to_message",
    "message_to_points",
    "rollouts_to_markers",
    "car_marker",
    "vector_to_message",
    "message_to_vector",
    "scalar_to_message",
    "diagnostics_to_message",
    "message_to_diagnostics",
    "reset_to_message",
    "message_to_joy",
]

Stamp: TypeAlias = float | Time

CMD_JOINTS = ("drive", "steering")
PWM_JOINTS = ("esc", "servo")
HISTORY_WIDTH = len(HISTORY_FIELDS)
DIAGNOSTIC_LEVELS = ("OK", "WARN", "ERROR", "STALE")  # index = DiagnosticStatus.level byte

_NS = 1_000_000_000
_INT32 = 2**31


class ConversionError(ValueError):
    """A message (or an array for one) does not have the layout its topic requires."""


class DiagnosticEntry(NamedTuple):
    """One DiagnosticStatus: ``level`` is one of ``DIAGNOSTIC_LEVELS``, values are strings."""

    name: str
    level: str
    message: str
    values: dict[str, str]


# --------------------------------------------------------------------------- time


def time_to_seconds(stamp) -> float:
    """Seconds of a ``builtin_interfaces/Time`` (or ``rclpy.time.Time``), correctly rounded."""
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        ns = int(stamp.sec) * _NS + int(stamp.nanosec)
    elif hasattr(stamp, "nanoseconds"):
        ns = int(stamp.nanoseconds)
    else:
        raise ConversionError(f"time_to_seconds: {type(stamp).__name__} is not a Time (no sec/nanosec)")
    return ns / _NS  # int / int is correctly rounded in Python, even for wall-clock seconds


def seconds_to_time(t: float) -> Time:
    """The ``Time`` nearest to ``t`` seconds: ``sec = floor(t)``, ``nanosec`` in ``[0, 1e9)``."""
    t = float(t)
    if not math.isfinite(t) or not -_INT32 <= t < _INT32:
        raise ConversionError(f"stamp {t!r} s is not a finite time in the int32 seconds range")
    sec = math.floor(t)
    nanosec = round((t - sec) * _NS)  # t - floor(t) is exact in float64
    if nanosec >= _NS:
        sec, nanosec = sec + 1, nanosec - _NS
    if sec >= _INT32:
        raise ConversionError(f"stamp {t!r} s is not a finite time in the int32 seconds range")
    return Time(sec=sec, nanosec=nanosec)


def time_to_ns(stamp) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (exact, for stamps handed between processes)."""
    if not (hasattr(stamp, "sec") and hasattr(stamp, "nanosec")):
        raise ConversionError(f"time_to_ns: {type(stamp).__name__} is not a Time (no sec/nanosec)")
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_time(ns: int) -> Time:
    """The ``Time`` of ``ns`` integer nanoseconds (>= 0, within the int32 seconds range)."""
    ns = int(ns)
    if not 0 <= ns < _INT32 * _NS:
        raise ConversionError(f"stamp {ns} ns is not a time in the int32 seconds range")
    return Time(sec=ns // _NS, nanosec=ns % _NS)


def _time(stamp: Stamp) -> Time:
    if isinstance(stamp, Time):
        return Time(sec=stamp.sec, nanosec=stamp.nanosec)
    return seconds_to_time(stamp)


def _header(stamp: Stamp, frame_id: str = "") -> Header:
    return Header(stamp=_time(stamp), frame_id=frame_id)


# ------------------------------------------------------------------- array checks


def _vector(values, size: int, *, what: str, names: tuple[str, ...] | None = None) -> np.ndarray:
    """``values`` as a finite float64 ``(size,)`` array, else an error naming the bad entry."""
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"{what} must be numeric: {exc}") from None
    if v.shape != (size,):
        raise ConversionError(f"{what} must have shape ({size},), got {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        i = int(bad[0])
        label = f"[{i}] ({names[i]})" if names else f"[{i}]"
        raise ConversionError(f"{what}{label} is not finite: {v[i]!r}")
    return v


def _finite_rows(values, widths: tuple[int, ...], *, what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"{what} must be numeric: {exc}") from None
    if v.ndim != 2 or v.shape[1] not in widths:
        raise ConversionError(f"{what} must have shape (N, {'|'.join(map(str, widths))}), got {v.shape}")
    if not np.all(np.isfinite(v)):
        row = int(np.flatnonzero(~np.all(np.isfinite(v), axis=1))[0])
        raise ConversionError(f"{what} row {row} is not finite")
    return v


# ----------------------------------------------------------------------- odometry


def odometry_to_sample(msg: Odometry) -> OdomSample:
    """An ``OdomSample``: the header stamp (s), the 13-D state and the frame ids, values as sent.

    Nothing is validated or normalised here: ``OdometryIngest`` drops non-finite samples and
    non-unit quaternions and counts them (its diagnostics need to see them).
    """
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    state = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z, w.x, w.y, w.z], dtype=np.float64)
    return OdomSample(time_to_seconds(msg.header.stamp), state, msg.header.frame_id, msg.child_frame_id)


_CDR_LE = b"\x00\x01"  # the encapsulation of little-endian plain CDR, what Fast DDS sends for ROS 2
_STAMP = struct.Struct("<iI")
_LENGTH = struct.Struct("<I")
_POSE = struct.Struct("<7d")
_TWIST = struct.Struct("<6d")


def _cdr_string(body: memoryview, offset: int, what: str) -> tuple[str, int]:
    offset = (offset + 3) & ~3
    (n,) = _LENGTH.unpack_from(body, offset)
    offset += 4
    if n == 0 or offset + n > len(body) or body[offset + n - 1] != 0:
        raise ConversionError(f"/odom serialized message: {what} is not a terminated string")
    return bytes(body[offset:offset + n - 1]).decode("utf-8", "replace"), offset + n


def odometry_from_cdr(raw: bytes) -> OdomSample:
    """``odometry_to_sample`` of a serialized nav_msgs/Odometry (a raw subscription's bytes), reading
    only the stamp, the frame ids, the pose and the twist: a few microseconds instead of a full
    deserialisation, so that a flood of bad messages is cheap to refuse. Any encapsulation other
    than little-endian plain CDR falls back to the full deserialisation."""
    if raw[:2] != _CDR_LE:
        from rclpy.serialization import deserialize_message

        return odometry_to_sample(deserialize_message(raw, Odometry))
    try:
        body = memoryview(raw)[4:]
        sec, nanosec = _STAMP.unpack_from(body, 0)
        frame_id, offset = _cdr_string(body, 8, "header.frame_id")
        child_frame_id, offset = _cdr_string(body, offset, "child_frame_id")
        offset = (offset + 7) & ~7
        pose = _POSE.unpack_from(body, offset)
        twist = _TWIST.unpack_from(body, offset + _POSE.size + 36 * 8)  # after the pose covariance
    except struct.error as exc:
        raise ConversionError(f"/odom serialized message is truncated ({len(raw)} bytes): {exc}") from None
    return OdomSample((sec * _NS + nanosec) / _NS, np.array(pose + twist, dtype=np.float64), frame_id, child_frame_id)


def state_to_odometry(stamp: Stamp, state, *, frame_id: str = "odom", child_frame_id: str = "base_link") -> Odometry:
    """An Odometry carrying the 13-D ``state`` (pose in ``frame_id``, twist in the body frame)."""
    s = _vector(state, STATE_DIM, what="state", names=FIELDS).tolist()
    msg = Odometry(header=_header(stamp, frame_id), child_frame_id=child_frame_id)
    pose, twist = msg.pose.pose, msg.twist.twist
    pose.position.x, pose.position.y, pose.position.z = s[0:3]
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = s[3:7]
    twist.linear.x, twist.linear.y, twist.linear.z = s[7:10]
    twist.angular.x, twist.angular.y, twist.angular.z = s[10:13]
    return msg


# ------------------------------------------------------------- commands and pulses


def _joint_index(msg: JointState, joint: str, *, topic: str) -> int:
    try:
        return list(msg.name).index(joint)
    except ValueError:
        raise ConversionError(f"{topic} JointState.name has no joint {joint!r} (got {list(msg.name)})") from None


def _joint_value(msg: JointState, joint: str, field_name: str, *, topic: str) -> float:
    i = _joint_index(msg, joint, topic=topic)
    values = getattr(msg, field_name)
    if len(values) <= i:
        raise ConversionError(
            f"{topic} JointState.{field_name} has {len(values)} entries, needs index {i} for joint {joint!r}")
    value = float(values[i])
    if not math.isfinite(value):
        raise ConversionError(f"{topic} JointState.{field_name}[{i}] ({joint}) is not finite: {value!r}")
    return value


def command_to_message(stamp: Stamp, action) -> JointState:
    """``/optcar/cmd``: ``velocity[0] = v_cmd``, ``position[1] = steer``; stamp = the planned-from state's."""
    v_cmd, steer = _vector(action, 2, what="action", names=("v_cmd", "steer")).tolist()
    return JointState(header=_header(stamp), name=list(CMD_JOINTS), position=[0.0, steer], velocity=[v_cmd, 0.0])


def message_to_command(msg: JointState, *, topic: str = "/optcar/cmd") -> tuple[float, np.ndarray]:
    """``(stamp, [v_cmd, steer])`` from a command JointState, joints looked up by name."""
    v_cmd = _joint_value(msg, "drive", "velocity", topic=topic)
    steer = _joint_value(msg, "steering", "position", topic=topic)
    return time_to_seconds(msg.header.stamp), np.array([v_cmd, steer], dtype=np.float64)


def pulses_to_message(stamp: Stamp, esc_us: float, servo_us: float) -> JointState:
    """``/optcar/pwm``: ``position`` = the ESC and servo pulse widths in microseconds."""
    esc, servo = _vector([esc_us, servo_us], 2, what="pulses", names=PWM_JOINTS).tolist()
    return JointState(header=_header(stamp), name=list(PWM_JOINTS), position=[esc, servo])


def message_to_pulses(msg: JointState, *, topic: str = "/optcar/pwm") -> tuple[float, float, float]:
    """``(stamp, esc_us, servo_us)`` from a pulse JointState, joints looked up by name."""
    esc = _joint_value(msg, "esc", "position", topic=topic)
    servo = _joint_value(msg, "servo", "position", topic=topic)
    return time_to_seconds(msg.header.stamp), esc, servo


# ------------------------------------------------------------------------ history


def history_to_message(stamp: Stamp, packed) -> Float32MultiArray:
    """``/optcar/history``: the ``(n+1, 15)`` packed history, its current stamp in ``dim[0].label``."""
    packed = np.asarray(packed, dtype=np.float64)
    if packed.ndim != 2 or packed.shape[0] < 1 or packed.shape[1] != HISTORY_WIDTH:
        raise ConversionError(f"/optcar/history packed must have shape (n+1 >= 1, {HISTORY_WIDTH}), got {packed.shape}")
    if not np.all(np.isfinite(packed)):
        raise ConversionError("/optcar/history packed has non-finite values")
    t = _time(stamp)
    if t.sec < 0:
        raise ConversionError(f"/optcar/history stamp must not be negative, got {t.sec}.{t.nanosec:09d}")
    rows = packed.shape[0]
    layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=step_label((t.sec, t.nanosec)), size=rows, stride=rows * HISTORY_WIDTH),
             MultiArrayDimension(label="field", size=HISTORY_WIDTH, stride=HISTORY_WIDTH)],
        data_offset=0,
    )
    data = array.array("f", np.ascontiguousarray(packed, dtype=np.float32).tobytes())
    return Float32MultiArray(layout=layout, data=data)


def message_to_history(msg: Float32MultiArray, *, topic: str = "/optcar/history") -> tuple[float, np.ndarray]:
    """``(stamp, packed)`` with ``packed`` float64 ``(n+1, 15)``, after checking the layout."""
    dims = msg.layout.dim
    if len(dims) != 2:
        raise ConversionError(f"{topic} layout.dim must have 2 entries (step, field), got {len(dims)}")
    step, fld = dims
    try:
        sec, nanosec = parse_step_label(step.label)
    except ValueError:
        raise ConversionError(
            f"{topic} layout.dim[0].label must be 'step;stamp=<sec>.<nanosec 9 digits>', got {step.label!r}") from None
    if fld.label != "field":
        raise ConversionError(f"{topic} layout.dim[1].label must be 'field', got {fld.label!r}")
    if fld.size != HISTORY_WIDTH or fld.stride != HISTORY_WIDTH:
        raise ConversionError(
            f"{topic} layout.dim[1] must have size = stride = {HISTORY_WIDTH}, "
            f"got size {fld.size}, stride {fld.stride}")
    rows = step.size
    if rows < 1 or step.stride != rows * HISTORY_WIDTH:
        raise ConversionError(
            f"{topic} layout.dim[0] must have size >= 1 and stride = size * {HISTORY_WIDTH}, "
            f"got size {rows}, stride {step.stride}")
    if msg.layout.data_offset != 0:
        raise ConversionError(f"{topic} layout.data_offset must be 0, got {msg.layout.data_offset}")
    data = np.frombuffer(msg.data, dtype=np.float32) if isinstance(msg.data, array.array) \
        else np.asarray(msg.data, dtype=np.float32)
    if data.size != rows * HISTORY_WIDTH:
        raise ConversionError(f"{topic} data has {data.size} values, layout.dim[0].stride says {rows * HISTORY_WIDTH}")
    packed = data.astype(np.float64).reshape(rows, HISTORY_WIDTH)
    if not np.all(np.isfinite(packed)):
        raise ConversionError(f"{topic} data has non-finite values")
    return (sec * _NS + nanosec) / _NS, packed


# -------------------------------------------------------------------- paths, markers


def _positions(values, *, what: str, widths: tuple[int, ...]) -> np.ndarray:
    """xyz ``(N, 3)`` from states (13) or positions (2 or 3) ``(N, D)``; z = 0 for 2-D."""
    v = _finite_rows(values, widths, what=what)
    if v.shape[1] == 2:
        return np.concatenate([v, np.zeros((v.shape[0], 1))], axis=1)
    return v[:, :3]


def path_to_message(stamp: Stamp, states, frame_id: str = "odom") -> PathMsg:
    """A nav_msgs/Path through ``states`` ``(N, 13)`` or positions ``(N, 2|3)``.

    States give each pose its own orientation; positions are oriented along the direction to the
    next point (the last point keeps the previous heading, a single point the identity).
    """
    v = _finite_rows(states, (2, 3, STATE_DIM), what="path states")
    xyz = _positions(v, what="path states", widths=(2, 3, STATE_DIM))
    if v.shape[1] == STATE_DIM:
        quats = v[:, QUAT]
    else:
        quats = np.zeros((v.shape[0], 4))
        quats[:, 3] = 1.0
        if v.shape[0] > 1:
            d = np.diff(xyz[:, :2], axis=0)
            yaw = np.arctan2(d[:, 1], d[:, 0])
            yaw = np.append(yaw, yaw[-1])
            quats[:, 2], quats[:, 3] = np.sin(0.5 * yaw), np.cos(0.5 * yaw)
    header = _header(stamp, frame_id)
    poses = []
    for (x, y, z), (qx, qy, qz, qw) in zip(xyz.tolist(), quats.tolist()):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = x, y, z
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
        poses.append(PoseStamped(header=header, pose=pose))
    return PathMsg(header=header, poses=poses)


def message_to_points(msg: PathMsg) -> np.ndarray:
    """The xy positions ``(n, 2)`` of a Path's poses."""
    return np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=np.float64).reshape(-1, 2)


def rollouts_to_markers(
    stamp: Stamp,
    trajectories,
    *,
    frame_id: str = "odom",
    namespace: str = "rollouts",
    max_count: int = 32,
    width: float = 0.02,
    color: tuple[float, float, float, float] = (0.1, 0.6, 1.0, 0.35),
    costs=None,
) -> MarkerArray:
    """A DELETEALL marker, then one thin LINE_STRIP per rollout, for the first ``max_count``.

    ``trajectories`` is ``(K, N, 13)`` states (or ``(K, N, 2|3)`` positions); pass them best
    first when ``K > max_count``. ``width`` is the line width (m), ``color`` RGBA in [0, 1].
    With ``costs`` (K,) the rollouts go best first, and each is coloured by its cost's rank among
    them, from green (the lowest) to red (the highest), at ``color``'s alpha.
    """
    if max_count < 0:
        raise ConversionError(f"rollouts max_count must be >= 0, got {max_count}")
    traj = np.asarray(trajectories, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] not in (2, 3, STATE_DIM):
        raise ConversionError(f"rollouts trajectories must have shape (K, N, 13|3|2), got {traj.shape}")
    header = _header(stamp, frame_id)
    markers = [Marker(header=header, ns=namespace, id=0, action=Marker.DELETEALL)]
    r, g, b, a = (float(c) for c in color)
    colours = [(r, g, b)] * traj.shape[0]
    if costs is not None:
        c = np.asarray(costs, dtype=np.float64)
        if c.shape != (traj.shape[0],):
            raise ConversionError(f"rollouts costs must have shape ({traj.shape[0]},), got {c.shape}")
        order = np.argsort(np.where(np.isfinite(c), c, np.inf), kind="stable")
        traj = traj[order]
        rank = np.linspace(0.0, 1.0, len(order)) if len(order) > 1 else np.zeros(len(order))
        colours = [(0.1 + 0.8 * q, 0.8 - 0.6 * q, 0.2 - 0.1 * q) for q in rank]
    for k in range(min(traj.shape[0], max_count)):
        xyz = _positions(traj[k], what=f"rollouts trajectory {k}", widths=(2, 3, STATE_DIM))
        m = Marker(header=header, ns=namespace, id=k, type=Marker.LINE_STRIP, action=Marker.ADD)
        m.pose.orientation.w = 1.0
        m.scale.x = float(width)
        m.color.r, m.color.g, m.color.b = colours[k]
        m.color.a = a
        m.points = [Point(x=x, y=y, z=z) for x, y, z in xyz.tolist()]
        markers.append(m)
    return MarkerArray(markers=markers)


def car_marker(
    stamp: Stamp,
    state,
    *,
    length: float,
    width: float,
    height: float,
    frame_id: str = "odom",
    namespace: str = "car",
    color: tuple[float, float, float, float] = (1.0, 0.55, 0.0, 0.6),
) -> Marker:
    """The car as a CUBE marker of its footprint, ``length`` along base_link's x, ``width`` along its y and
    ``height`` up (m), at the pose of the 13-D ``state`` in ``frame_id``.

    The box's centre is the state's position, base_link's origin: the project defines no offset between
    base_link and the middle of the car. Its orientation is the state's quaternion, normalised (RViz
    refuses a marker whose quaternion is not unit); a zero quaternion is an error. ``color`` is RGBA in
    [0, 1]. One marker, id 0 in ``namespace``, with no lifetime: each one replaces the last.
    """
    s = _vector(state, STATE_DIM, what="car state", names=FIELDS)
    size = _vector([length, width, height], 3, what="car size", names=("length", "width", "height"))
    if np.any(size <= 0.0):
        raise ConversionError(f"car size (length, width, height) must be positive, got {tuple(size.tolist())}")
    q = s[QUAT]
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise ConversionError("car state quaternion (qx, qy, qz, qw) is zero")
    m = Marker(header=_header(stamp, frame_id), ns=namespace, id=0, type=Marker.CUBE, action=Marker.ADD)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = s[0:3].tolist()
    o = m.pose.orientation
    o.x, o.y, o.z, o.w = (q / norm).tolist()
    m.scale.x, m.scale.y, m.scale.z = size.tolist()
    m.color.r, m.color.g, m.color.b, m.color.a = (float(c) for c in color)
    return m


# ------------------------------------------------------------ vectors, diagnostics


def vector_to_message(values, label: str = "context") -> Float32MultiArray:
    """A 1-D Float32MultiArray with one dimension ``label`` (e.g. the context vector ``c_t``)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ConversionError(f"{label} vector must be 1-D, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ConversionError(f"{label} vector has non-finite values")
    layout = MultiArrayLayout(dim=[MultiArrayDimension(label=label, size=v.size, stride=v.size)], data_offset=0)
    return Float32MultiArray(layout=layout, data=array.array("f", v.astype(np.float32).tobytes()))


def message_to_vector(msg: Float32MultiArray, *, label: str = "context",
                      topic: str = "/mppi_controller/context") -> np.ndarray:
    """The float64 vector of a 1-D Float32MultiArray made by ``vector_to_message``."""
    dims = msg.layout.dim
    if len(dims) != 1 or dims[0].label != label:
        raise ConversionError(f"{topic} layout.dim must be one dimension labelled {label!r}, got "
                              f"{[d.label for d in dims]}")
    data = np.asarray(msg.data, dtype=np.float32).astype(np.float64)
    if data.size != dims[0].size:
        raise ConversionError(f"{topic} data has {data.size} values, layout.dim[0].size says {dims[0].size}")
    return data


def scalar_to_message(value, *, what: str = "value") -> Float32:
    """A std_msgs/Float32 carrying the finite number ``value`` (a plot's series: ``~/v_ref``,
    ``~/loop_ms``); ``what`` names it in the error for a non-finite one."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConversionError(f"{what} must be a number: {exc}") from None
    if not math.isfinite(v):
        raise ConversionError(f"{what} is not finite: {v!r}")
    return Float32(data=v)


def diagnostics_to_message(stamp: Stamp, name: str, level: str, message: str,
                           values: Mapping[str, object]) -> DiagnosticArray:
    """A DiagnosticArray with one status; ``level`` in ``DIAGNOSTIC_LEVELS``, values via ``str``."""
    if level not in DIAGNOSTIC_LEVELS:
        raise ConversionError(f"diagnostics level must be one of {DIAGNOSTIC_LEVELS}, got {level!r}")
    status = DiagnosticStatus(
        level=bytes([DIAGNOSTIC_LEVELS.index(level)]), name=name, message=message,
        values=[KeyValue(key=str(k), value=v if isinstance(v, str) else str(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=_header(stamp), status=[status])


def message_to_diagnostics(msg: DiagnosticArray, *, topic: str = "/diagnostics") -> list[DiagnosticEntry]:
    """One ``DiagnosticEntry(name, level, message, values)`` per status, in message order."""
    out = []
    for i, status in enumerate(msg.status):
        level = status.level
        code = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
        if not 0 <= code < len(DIAGNOSTIC_LEVELS):
            raise ConversionError(f"{topic} DiagnosticArray.status[{i}].level {code} is not OK/WARN/ERROR/STALE")
        out.append(DiagnosticEntry(status.name, DIAGNOSTIC_LEVELS[code], status.message,
                                   {kv.key: kv.value for kv in status.values}))
    return out


def reset_to_message(reason: str) -> String:
    """``/optcar/reset``: ``data`` = the reason the history clears."""
    if not reason:
        raise ConversionError("/optcar/reset reason must be a non-empty string")
    return String(data=reason)


# ------------------------------------------------------------------------ joystick


def message_to_joy(msg: Joy) -> tuple[list[float], list[int]]:
    """``(axes, buttons)`` of a ``sensor_msgs/Joy`` as plain lists (axes in [-1, 1] by the driver's
    convention; a non-finite axis reads as 0, which the teleop mapping treats as centred)."""
    axes = [float(a) if math.isfinite(a) else 0.0 for a in msg.axes]
    return axes, [int(b) for b in msg.buttons]
