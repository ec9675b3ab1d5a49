"""optcar_ros.convert: message <-> numpy round trips and layout errors (message classes only, no DDS)."""

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from hypothesis import given, settings, strategies as st
from rclpy.time import Time as RclpyTime
from sensor_msgs.msg import JointState
from std_msgs.msg import MultiArrayDimension
from visualization_msgs.msg import Marker

from optcar_core.stack.odometry import OdomSample
from optcar_ros import convert as cv

pytestmark = pytest.mark.ros

FAST = settings(max_examples=60, deadline=None)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
float32s = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=32)
wall_seconds = st.integers(min_value=0, max_value=2**31 - 1)  # includes ~1.7e9 (wall clock) and beyond
nanoseconds = st.integers(min_value=0, max_value=999_999_999)


@st.composite
def unit_quaternions(draw):
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4)))
    norm = np.linalg.norm(q)
    if norm < 1e-3:
        q, norm = np.array([0.0, 0.0, 0.0, 1.0]), 1.0
    return q / norm


@st.composite
def states(draw):
    rest = draw(st.lists(finite, min_size=9, max_size=9))
    return np.concatenate([rest[:3], draw(unit_quaternions()), rest[3:]])


# ------------------------------------------------------------------------------- time


@FAST
@given(sec=wall_seconds, nanosec=nanoseconds)
def test_time_to_seconds_and_back_is_within_float64_resolution(sec, nanosec):
    t = cv.time_to_seconds(Time(sec=sec, nanosec=nanosec))
    exact_ns = sec * 10**9 + nanosec
    back = cv.seconds_to_time(t)
    # float64 holds t to half a spacing; seconds_to_time then rounds to the nearest nanosecond.
    tolerance_ns = math.ceil(np.spacing(t) * 1e9 / 2) + 1
    assert abs(back.sec * 10**9 + back.nanosec - exact_ns) <= tolerance_ns
    assert 0 <= back.nanosec < 10**9
    if sec < 2**22:  # spacing below 1 ns: nanoseconds survive exactly
        assert (back.sec, back.nanosec) == (sec, nanosec)


@FAST
@given(t=st.floats(min_value=0.0, max_value=2**31 - 1, allow_nan=False))
def test_seconds_to_time_and_back_returns_the_same_float_for_wall_clock_stamps(t):
    back = cv.time_to_seconds(cv.seconds_to_time(t))
    assert abs(back - t) <= 0.5e-9 + np.spacing(t)
    if t >= 2**23:  # spacing above 1 ns: the nearest nanosecond maps back to t itself
        assert back == t


def test_time_hand_values():
    # 1.7e9 s + 1 ns is not representable: the float is the nearest double, 1700000000.0
    assert cv.time_to_seconds(Time(sec=1_700_000_000, nanosec=1)) == 1_700_000_000.0
    assert cv.time_to_seconds(Time(sec=3, nanosec=250_000_000)) == 3.25
    t = cv.seconds_to_time(1.999_999_999_9)  # rounds up into the next second, not nanosec = 1e9
    assert (t.sec, t.nanosec) == (2, 0)
    t = cv.seconds_to_time(-0.25)  # sec = floor(t), nanosec >= 0
    assert (t.sec, t.nanosec) == (-1, 750_000_000)
    assert cv.time_to_seconds(RclpyTime(seconds=5, nanoseconds=5_000_000)) == 5.005
    for bad in (math.nan, math.inf, 2.0**31):
        with pytest.raises(cv.ConversionError, match="stamp"):
            cv.seconds_to_time(bad)


# --------------------------------------------------------------------------- odometry


@FAST
@given(state=states(), sec=wall_seconds, nanosec=nanoseconds)
def test_odometry_round_trip_is_exact(state, sec, nanosec):
    stamp = Time(sec=sec, nanosec=nanosec)
    msg = cv.state_to_odometry(stamp, state, frame_id="odom", child_frame_id="base_link")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nanosec)
    sample = cv.odometry_to_sample(msg)
    assert isinstance(sample, OdomSample)
    np.testing.assert_array_equal(sample.state, state)  # float64 in, float64 out: bit-exact
    assert sample.state.dtype == np.float64 and sample.state.shape == (13,)
    assert sample.stamp == (sec * 10**9 + nanosec) / 10**9
    assert (sample.frame_id, sample.child_frame_id) == ("odom", "base_link")


@FAST
@given(state=states(), t=st.floats(min_value=0.0, max_value=2e9, allow_nan=False))
def test_odometry_round_trip_with_float_stamps(state, t):
    sample = cv.odometry_to_sample(cv.state_to_odometry(t, state))
    np.testing.assert_array_equal(sample.state, state)
    assert abs(sample.stamp - t) <= 0.5e-9 + np.spacing(t)


def test_odometry_fields_land_where_ros_puts_them():
    state = np.arange(13.0) + 1.0  # px..wz = 1..13
    msg = cv.state_to_odometry(2.5, state, frame_id="map", child_frame_id="imu")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    np.testing.assert_allclose([p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z, w.x, w.y, w.z], state)
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "imu")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 500_000_000)


def test_state_to_odometry_rejects_bad_states_naming_the_field():
    with pytest.raises(cv.ConversionError, match=r"shape \(13,\)"):
        cv.state_to_odometry(0.0, np.zeros(12))
    bad = np.zeros(13)
    bad[8] = np.nan
    with pytest.raises(cv.ConversionError, match=r"state\[8\] \(vy\)"):
        cv.state_to_odometry(0.0, bad)


# --------------------------------------------------------------- commands and pulses


@FAST
@given(v=finite, steer=finite, t=st.floats(0.0, 2e9, allow_nan=False))
def test_command_round_trip(v, steer, t):
    msg = cv.command_to_message(t, np.array([v, steer]))
    assert list(msg.name) == ["drive", "steering"]
    assert msg.velocity[0] == v and msg.position[1] == steer and msg.position[0] == 0.0 and msg.velocity[1] == 0.0
    stamp, action = cv.message_to_command(msg)
    np.testing.assert_array_equal(action, [v, steer])
    assert abs(stamp - t) <= 0.5e-9 + np.spacing(t)


def test_command_is_read_by_joint_name_in_any_order():
    msg = JointState(name=["steering", "drive"], position=[0.3, 0.0], velocity=[0.0, 4.5])
    msg.header.stamp = Time(sec=7, nanosec=20_000_000)
    stamp, action = cv.message_to_command(msg)
    assert stamp == 7.02
    np.testing.assert_array_equal(action, [4.5, 0.3])


def test_command_errors_name_the_field():
    with pytest.raises(cv.ConversionError, match=r"/optcar/cmd JointState.name has no joint 'drive'"):
        cv.message_to_command(JointState(name=["steering"], position=[0.1], velocity=[0.0]))
    with pytest.raises(cv.ConversionError, match=r"JointState.velocity\[0\] \(drive\) is not finite"):
        cv.message_to_command(JointState(name=["drive", "steering"], position=[0.0, 0.1], velocity=[math.nan, 0.0]))
    with pytest.raises(cv.ConversionError, match=r"JointState.position has 0 entries"):
        cv.message_to_command(JointState(name=["drive", "steering"], velocity=[1.0, 0.0]))
    with pytest.raises(cv.ConversionError, match=r"action\[1\] \(steer\)"):
        cv.command_to_message(0.0, [1.0, math.inf])


@FAST
@given(esc=st.floats(800.0, 2200.0), servo=st.floats(800.0, 2200.0), sec=wall_seconds, nanosec=nanoseconds)
def test_pulses_round_trip(esc, servo, sec, nanosec):
    msg = cv.pulses_to_message(Time(sec=sec, nanosec=nanosec), esc, servo)
    assert list(msg.name) == ["esc", "servo"] and list(msg.position) == [esc, servo]
    stamp, esc_back, servo_back = cv.message_to_pulses(msg)
    assert (esc_back, servo_back) == (esc, servo)
    assert stamp == (sec * 10**9 + nanosec) / 10**9


def test_pulses_missing_joint_names_the_topic():
    with pytest.raises(cv.ConversionError, match=r"/optcar/pwm JointState.name has no joint 'servo'"):
        cv.message_to_pulses(JointState(name=["esc"], position=[1500.0]))


# ---------------------------------------------------------------------------- history


@FAST
@given(rows=st.integers(1, 12), data=st.data(), sec=wall_seconds, nanosec=nanoseconds)
def test_history_round_trip_with_the_stamp_in_the_label(rows, data, sec, nanosec):
    values = data.draw(st.lists(float32s, min_size=rows * 15, max_size=rows * 15))
    packed = np.array(values, dtype=np.float64).reshape(rows, 15)  # float32-exact values survive exactly
    msg = cv.history_to_message(Time(sec=sec, nanosec=nanosec), packed)
    step, fld = msg.layout.dim
    assert step.label == f"step;stamp={sec}.{nanosec:09d}"
    assert (step.size, step.stride, fld.label, fld.size, fld.stride) == (rows, rows * 15, "field", 15, 15)
    stamp, back = cv.message_to_history(msg)
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, packed)
    assert stamp == (sec * 10**9 + nanosec) / 10**9


def test_history_label_of_a_float_stamp_and_float32_rounding():
    packed = np.zeros((3, 15))
    packed[0, 0] = 0.1  # float32(0.1) = 0.100000001490116...
    msg = cv.history_to_message(12.34, packed)
    assert msg.layout.dim[0].label == "step;stamp=12.340000000"
    stamp, back = cv.message_to_history(msg)
    assert stamp == 12.34
    np.testing.assert_allclose(back[0, 0], 0.1, rtol=1e-7)
    assert back[0, 0] == float(np.float32(0.1))


def _history(rows=2):
    return cv.history_to_message(1.0, np.zeros((rows, 15)))


@pytest.mark.parametrize("break_it, field", [
    (lambda m: m.layout.dim.pop(), r"layout.dim must have 2 entries"),
    (lambda m: setattr(m.layout.dim[0], "label", "step"), r"layout.dim\[0\].label"),
    (lambda m: setattr(m.layout.dim[0], "label", "step;stamp=1.5"), r"layout.dim\[0\].label"),
    (lambda m: setattr(m.layout.dim[1], "label", "fields"), r"layout.dim\[1\].label"),
    (lambda m: setattr(m.layout.dim[1], "size", 14), r"layout.dim\[1\] must have size = stride = 15"),
    (lambda m: setattr(m.layout.dim[0], "stride", 15), r"layout.dim\[0\] must have size >= 1 and stride"),
    (lambda m: setattr(m.layout, "data_offset", 1), r"layout.data_offset"),
    (lambda m: m.data.pop(), r"data has 29 values"),
    (lambda m: m.layout.dim.append(MultiArrayDimension(label="x", size=1, stride=1)), r"layout.dim must have 2"),
])
def test_history_layout_errors_name_the_layout_field(break_it, field):
    msg = _history()
    break_it(msg)
    with pytest.raises(cv.ConversionError, match=r"/optcar/history " + field):
        cv.message_to_history(msg)


def test_history_packing_rejects_bad_arrays():
    with pytest.raises(cv.ConversionError, match=r"shape \(n\+1 >= 1, 15\)"):
        cv.history_to_message(0.0, np.zeros((3, 13)))
    with pytest.raises(cv.ConversionError, match="non-finite"):
        cv.history_to_message(0.0, np.full((2, 15), np.nan))
    with pytest.raises(cv.ConversionError, match="negative"):
        cv.history_to_message(-1.0, np.zeros((2, 15)))


# ------------------------------------------------------------------ paths and markers


def test_path_from_states_keeps_their_orientation_and_points_round_trip():
    states = np.zeros((4, 13))
    states[:, 0], states[:, 1], states[:, 2] = [0, 1, 2, 3], [5, 6, 7, 8], 0.5
    states[:, 5], states[:, 6] = math.sin(0.2), math.cos(0.2)  # yaw 0.4 about +z
    msg = cv.path_to_message(3.0, states)
    assert msg.header.frame_id == "odom" and len(msg.poses) == 4
    assert all(p.header.frame_id == "odom" and p.header.stamp.sec == 3 for p in msg.poses)
    assert msg.poses[2].pose.position.z == 0.5 and msg.poses[2].pose.orientation.z == math.sin(0.2)
    np.testing.assert_array_equal(cv.message_to_points(msg), states[:, :2])


def test_path_from_positions_faces_along_the_path():
    # (0,0) -> (1,1) -> (1,2): headings pi/4, pi/2, and the last point keeps pi/2
    msg = cv.path_to_message(0.0, np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 2.0]]), frame_id="map")
    qz = [p.pose.orientation.z for p in msg.poses]
    qw = [p.pose.orientation.w for p in msg.poses]
    np.testing.assert_allclose(qz, np.sin([math.pi / 8, math.pi / 4, math.pi / 4]), atol=1e-15)
    np.testing.assert_allclose(qw, np.cos([math.pi / 8, math.pi / 4, math.pi / 4]), atol=1e-15)
    assert msg.header.frame_id == "map" and msg.poses[0].pose.position.z == 0.0
    assert cv.message_to_points(cv.path_to_message(0.0, np.zeros((0, 3)))).shape == (0, 2)
    with pytest.raises(cv.ConversionError, match=r"path states must have shape \(N, 2\|3\|13\)"):
        cv.path_to_message(0.0, np.zeros((5, 4)))


@pytest.mark.parametrize("k, max_count, expected", [(100, 32, 32), (3, 32, 3), (5, 0, 0), (32, 32, 32)])
def test_rollout_markers_are_limited_and_start_with_deleteall(k, max_count, expected):
    n = 7
    traj = np.zeros((k, n, 13))
    traj[..., 0] = np.arange(k)[:, None]  # rollout k runs along x = k
    traj[..., 1] = np.arange(n)[None, :]
    markers = cv.rollouts_to_markers(1.5, traj, namespace="mppi", max_count=max_count).markers
    assert len(markers) == 1 + expected
    assert markers[0].action == Marker.DELETEALL
    lines = markers[1:]
    assert [m.id for m in lines] == list(range(expected))
    for i, m in enumerate(lines):
        assert m.type == Marker.LINE_STRIP and m.ns == "mppi" and m.header.frame_id == "odom"
        assert m.scale.x <= 0.05 and 0.0 < m.color.a < 1.0 and m.pose.orientation.w == 1.0
        assert len(m.points) == n and m.points[3].x == i and m.points[3].y == 3.0


def test_rollout_markers_with_costs_go_best_first_from_green_to_red():
    traj = np.zeros((3, 4, 13))
    traj[..., 0] = np.array([10.0, 20.0, 30.0])[:, None]  # rollout k runs along x = 10 (k + 1)
    markers = cv.rollouts_to_markers(0.0, traj, costs=[5.0, 1.0, float("nan")]).markers[1:]
    # order by cost: rollout 1 (1.0), rollout 0 (5.0), then the NaN one last
    assert [m.points[0].x for m in markers] == [20.0, 10.0, 30.0]
    # rank 0, 1/2, 1: (0.1 + 0.8 q, 0.8 - 0.6 q, 0.2 - 0.1 q)
    np.testing.assert_allclose([(m.color.r, m.color.g, m.color.b) for m in markers],
                               [(0.1, 0.8, 0.2), (0.5, 0.5, 0.15), (0.9, 0.2, 0.1)], atol=1e-6)
    assert [m.color.a for m in markers] == pytest.approx([0.35] * 3)
    with pytest.raises(cv.ConversionError, match=r"costs must have shape \(3,\)"):
        cv.rollouts_to_markers(0.0, traj, costs=[1.0])


def test_rollout_markers_reject_bad_shapes():
    with pytest.raises(cv.ConversionError, match=r"\(K, N, 13\|3\|2\)"):
        cv.rollouts_to_markers(0.0, np.zeros((2, 5)))
    with pytest.raises(cv.ConversionError, match="max_count"):
        cv.rollouts_to_markers(0.0, np.zeros((2, 5, 13)), max_count=-1)


def test_car_marker_is_a_box_of_the_given_size_at_the_state_pose():
    # a state at (1.5, -2, 0.1) whose quaternion (0, 0, 2, 2) is not unit: normalised it is
    # (0, 0, 2, 2) / (2 sqrt 2) = (0, 0, sqrt(2)/2, sqrt(2)/2), i.e. yaw pi/2 (qz = sin(pi/4), qw = cos(pi/4))
    state = np.zeros(13)
    state[0:3] = [1.5, -2.0, 0.1]
    state[3:7] = [0.0, 0.0, 2.0, 2.0]
    m = cv.car_marker(1.5, state, length=0.9, width=0.5, height=0.3, frame_id="world")
    assert m.type == Marker.CUBE and m.action == Marker.ADD and (m.ns, m.id) == ("car", 0)
    assert m.header.frame_id == "world" and (m.header.stamp.sec, m.header.stamp.nanosec) == (1, 500_000_000)
    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == (1.5, -2.0, 0.1)  # base_link, no offset
    o = m.pose.orientation
    assert (o.x, o.y) == (0.0, 0.0) and (o.z, o.w) == pytest.approx((math.sqrt(2) / 2, math.sqrt(2) / 2))
    assert (m.scale.x, m.scale.y, m.scale.z) == (0.9, 0.5, 0.3)  # length along x, width along y, height up
    assert 0.0 < m.color.a <= 1.0
    assert m.lifetime.sec == 0 and m.lifetime.nanosec == 0  # each marker replaces the last


def test_car_marker_refuses_a_zero_quaternion_a_bad_size_and_a_non_finite_state():
    state = np.zeros(13)
    with pytest.raises(cv.ConversionError, match="quaternion .* is zero"):
        cv.car_marker(0.0, state, length=0.9, width=0.5, height=0.3)
    state[6] = 1.0
    with pytest.raises(cv.ConversionError, match=r"must be positive, got \(0.9, 0.0, 0.3\)"):
        cv.car_marker(0.0, state, length=0.9, width=0.0, height=0.3)
    state[0] = math.nan
    with pytest.raises(cv.ConversionError, match=r"car state\[0\] \(px\) is not finite"):
        cv.car_marker(0.0, state, length=0.9, width=0.5, height=0.3)


def test_scalar_message_carries_a_finite_number_and_names_a_bad_one():
    assert cv.scalar_to_message(4.0).data == 4.0
    assert cv.scalar_to_message(np.float32(3.5)).data == 3.5
    with pytest.raises(cv.ConversionError, match="v_ref is not finite: nan"):
        cv.scalar_to_message(math.nan, what="v_ref")
    with pytest.raises(cv.ConversionError, match="v_ref must be a number"):
        cv.scalar_to_message("fast", what="v_ref")


# ------------------------------------------------------- vectors, diagnostics, reset


def test_vector_message_round_trip():
    msg = cv.vector_to_message(np.array([0.5, -2.0, 3.25]))
    assert msg.layout.dim[0].label == "context" and msg.layout.dim[0].size == 3
    np.testing.assert_array_equal(cv.message_to_vector(msg), [0.5, -2.0, 3.25])
    with pytest.raises(cv.ConversionError, match="labelled 'context'"):
        cv.message_to_vector(cv.vector_to_message([1.0], label="other"))
    with pytest.raises(cv.ConversionError, match="1-D"):
        cv.vector_to_message(np.zeros((2, 2)))


def test_diagnostics_round_trip():
    msg = cv.diagnostics_to_message(4.0, "mppi_controller: control loop", "WARN", "slow",
                                    {"loop_p50_ms": 3.5, "deadline_misses": 2, "model": "dbm"})
    assert msg.status[0].level == b"\x01"  # DiagnosticStatus.WARN
    assert msg.header.stamp.sec == 4
    [entry] = cv.message_to_diagnostics(msg)
    assert entry == ("mppi_controller: control loop", "WARN", "slow",
                     {"loop_p50_ms": "3.5", "deadline_misses": "2", "model": "dbm"})
    assert entry.level == "WARN"
    for level, code in zip(cv.DIAGNOSTIC_LEVELS, range(4)):
        assert cv.diagnostics_to_message(0.0, "n", level, "", {}).status[0].level == bytes([code])
    with pytest.raises(cv.ConversionError, match="level"):
        cv.diagnostics_to_message(0.0, "n", "FATAL", "", {})


def test_reset_message():
    assert cv.reset_to_message("clock_jump").data == "clock_jump"
    with pytest.raises(cv.ConversionError, match="reason"):
        cv.reset_to_message("")


def test_the_failsafe_builds_its_neutral_message_in_the_pulses_layout():
    """optcar_ros.failsafe builds /optcar/pwm itself (convert would load torch into that small process)."""
    from optcar_ros.failsafe import PWM_JOINTS, neutral_message

    assert PWM_JOINTS == cv.PWM_JOINTS
    assert cv.message_to_pulses(neutral_message(JointState, 1500, 1510.5)) == (0.0, 1500.0, 1510.5)
    assert neutral_message(JointState, 1500, 1510.5) == cv.pulses_to_message(0.0, 1500.0, 1510.5)


@pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")  # rosidl's parser, loaded by serialization
@pytest.mark.parametrize("frame_id, child", [("odom", "base_link"), ("", ""), ("map1", "b"), ("ödom", "base")])
def test_odometry_from_cdr_reads_what_the_full_deserialisation_reads(frame_id, child):
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(len(frame_id) + 7 * len(child))
    state = rng.normal(size=13)
    msg = cv.state_to_odometry(1234.5678901, state, frame_id=frame_id, child_frame_id=child)
    msg.pose.covariance = rng.normal(size=36).tolist()
    msg.twist.covariance = rng.normal(size=36).tolist()
    msg.pose.pose.position.x = float("nan")
    raw = serialize_message(msg)
    fast, full = cv.odometry_from_cdr(raw), cv.odometry_to_sample(msg)
    assert fast.stamp == full.stamp and fast.frame_id == full.frame_id and fast.child_frame_id == full.child_frame_id
    np.testing.assert_array_equal(fast.state, full.state)  # NaN included
    with pytest.raises(cv.ConversionError, match="truncated"):
        cv.odometry_from_cdr(raw[:60])
