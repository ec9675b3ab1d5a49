"""optcar_ros.params, the new contract: an integer is taken for every float parameter (at start-up and at
run time, exactly, never a bool), integer parameters stay integers, and an unknown key gets the closest
declared name ("did you mean") instead of the list of every name."""

from __future__ import annotations

import contextlib

import pytest
import rclpy
from rclpy.parameter import Parameter

from optcar_core.stack.mock_vehicle import MockVehicleConfig
from optcar_ros.mppi_controller import MppiControllerNode
from optcar_ros.params import ParameterError, as_double, check_unknown, declare_record, did_you_mean

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

SMALL = "mppi: {samples: 16, horizon: 10}\n    model: dbm\n    output_timeout: 0.0\n"


@contextlib.contextmanager
def node_with(make_node, tmp_path, text: str | None = None):
    """A node made in a context of its own, with ``text`` as its parameters file."""
    args = None
    if text is not None:
        path = tmp_path / "params.yaml"
        path.write_text(text)
        args = ["--ros-args", "--params-file", str(path)]
    context = rclpy.Context()
    rclpy.init(context=context, args=args)
    node = None
    try:
        node = make_node(context)
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=context)


def test_as_double_converts_exact_integers_and_arrays_only():
    assert as_double(Parameter("a", value=4)).value == 4.0
    assert as_double(Parameter("a", value=4)).type_ == Parameter.Type.DOUBLE
    assert as_double(Parameter("a", value=[1, 2])).value == [1.0, 2.0]
    assert as_double(Parameter("a", value=True)).type_ == Parameter.Type.BOOL  # a bool is not an integer here
    assert as_double(Parameter("a", value=2**60)).type_ == Parameter.Type.INTEGER  # not exact as a double
    assert as_double(Parameter("a", value="4")).type_ == Parameter.Type.STRING


def test_integers_for_float_parameters_at_start_up_and_at_run_time(tmp_path):
    """``v_ref: 4``, ``origin: [1, -2]``, ``lambda_: 1`` in a parameters file are the floats 4.0, [1.0, -2.0]
    and 1.0; ``ros2 param set ... cost.v_ref 5`` (an integer) sets 5.0. ``mppi.samples: 16.0`` stays refused."""
    text = ("mppi_controller:\n  ros__parameters:\n    " + SMALL +
            "    cost: {v_ref: 4}\n    reference: {origin: [1, -2], yaw: 0}\n    mppi.lambda_: 1\n")
    with node_with(lambda c: MppiControllerNode(context=c), tmp_path, text) as node:
        assert node.get_parameter("cost.v_ref").type_ == Parameter.Type.DOUBLE
        assert node.config.cost.v_ref == 4.0 and isinstance(node.config.cost.v_ref, float)
        assert node.config.reference.origin == (1.0, -2.0) and node.config.mppi.lambda_ == 1.0
        (result,) = node.set_parameters([Parameter("cost.v_ref", value=5)])
        assert result.successful, result.reason
        assert node.get_parameter("cost.v_ref").value == 5.0 and node.runtime.config.cost.v_ref == 5.0
        (result,) = node.set_parameters([Parameter("cost.v_ref", value=True)])
        assert not result.successful and "Wrong parameter type" in result.reason
    text = "mppi_controller:\n  ros__parameters:\n    " + SMALL.replace("samples: 16", "samples: 16.0")
    with pytest.raises(ParameterError, match=r"'mppi.samples' \(given 16.0\) is invalid"):
        with node_with(lambda c: MppiControllerNode(context=c), tmp_path, text):
            pass


def test_an_integer_for_a_float_of_a_record_declared_on_any_node(tmp_path):
    """The rule sits in the declaration, so every node's float parameters take integers (here a record on
    a plain node: amplitude, a float, and noise_std, a float array)."""
    text = "probe:\n  ros__parameters:\n    amplitude: 15\n    noise_std: [0, 0, 1, 0]\n"
    with node_with(lambda c: rclpy.create_node("probe", context=c), tmp_path, text) as node:
        record = declare_record(node, MockVehicleConfig)
        config = record.read()
        assert config.amplitude == 15.0 and config.noise_std == (0.0, 0.0, 1.0, 0.0)


def test_an_unknown_key_gets_the_closest_name_not_the_list_of_all(tmp_path):
    text = "mppi_controller:\n  ros__parameters:\n    " + SMALL + "    cost: {vref: 4.0}\n"
    with pytest.raises(ParameterError) as info:
        with node_with(lambda c: MppiControllerNode(context=c), tmp_path, text):
            pass
    message = str(info.value)
    assert "unknown parameter(s) cost.vref ('cost.vref': did you mean 'cost.v_ref'?)" in message, message
    assert "mppi.samples" not in message and "declared" not in message  # no list of the 50-odd names
    # a right name in the wrong record, among the controller's 50-odd (whole-name difflib alone says 'mppi.seed')
    text = "mppi_controller:\n  ros__parameters:\n    " + SMALL + "    mppi.v_ref: 4.0\n"
    with pytest.raises(ParameterError, match=r"'mppi.v_ref': did you mean 'cost.v_ref'\?"):
        with node_with(lambda c: MppiControllerNode(context=c), tmp_path, text):
            pass
    names = ["cost.v_ref", "cost.w_p", "mppi.samples", "mppi.lambda_"]
    assert did_you_mean("lamda", names) == ": did you mean 'mppi.lambda_'?"  # the leaf alone
    assert "no declared parameter is close" in did_you_mean("zzzz", names)


def test_frames_under_the_wildcard_section_reach_the_nodes_that_declare_them(tmp_path):
    """``/**: frame_id, child_frame_id`` (one place in vehicle.yaml) is read by the nodes that declare
    them and ignored, not refused, by the others."""
    text = "/**:\n  ros__parameters:\n    frame_id: world\n    child_frame_id: chassis\n"
    with node_with(lambda c: rclpy.create_node("probe", context=c,
                                               automatically_declare_parameters_from_overrides=False),
                   tmp_path, text) as node:
        check_unknown(node)  # declares neither: nothing to refuse
    text += "mppi_controller:\n  ros__parameters:\n    " + SMALL
    with node_with(lambda c: MppiControllerNode(context=c), tmp_path, text) as node:
        assert node.config.frame_id == "world"
