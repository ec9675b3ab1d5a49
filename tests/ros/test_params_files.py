"""optcar_ros.params_files: what rcl would drop without a word is an error naming the file, the section
and the parameter (no DDS; the processes' fail-fast is in tests/integration/test_sim_stack.py)."""

from pathlib import Path

import pytest

from optcar_ros.params_files import NODE_NAMES, ParamsFileError, check_files, main, params_files_in

CONFIG = Path(__file__).resolve().parents[2] / "optcar_ros" / "config"


@pytest.fixture
def write(tmp_path):
    def write(name, text):
        path = tmp_path / name
        path.write_text(text)
        return path
    return write


def problems(*paths):
    with pytest.raises(ParamsFileError) as info:
        check_files(paths)
    return [str(p) for p in info.value.problems]


def test_the_shipped_files_pass_alone_and_layered_as_the_launchers_and_docs_layer_them():
    check_files([CONFIG / "vehicle.yaml"])
    check_files([CONFIG / "sim.yaml"])
    check_files([CONFIG / "vehicle.yaml", CONFIG / "calibrate.yaml"])


def test_a_misspelled_node_section_is_an_error_with_a_did_you_mean(write):
    bad = write("run.yaml", "mppi_controler:\n  ros__parameters:\n    mppi: {samples: 64}\n")
    (message,) = problems(CONFIG / "sim.yaml", bad)
    assert message.startswith(f"{bad}: section 'mppi_controler' names no OptCar node")
    assert "did you mean 'mppi_controller'?" in message


def test_namespaced_and_wildcard_sections_are_accepted_and_a_namespaced_typo_is_not(write):
    check_files([write("ok.yaml", "/**:\n  ros__parameters:\n    use_sim_time: true\n"
                                  "/car1/pwm_output:\n  ros__parameters:\n    backend: topic\n"
                                  "/**/odom_ingest:\n  ros__parameters:\n    max_gap: 0.2\n")])
    (message,) = problems(write("bad.yaml", "/car1/pwm_ouput:\n  ros__parameters:\n    backend: topic\n"))
    assert "section '/car1/pwm_ouput'" in message and "did you mean 'pwm_output'?" in message


def test_a_section_without_ros__parameters_is_an_error_with_a_did_you_mean(write):
    bad = write("bad.yaml", "odom_ingest:\n  ros_parameters:\n    max_gap: 0.2\n")
    (message,) = problems(bad)
    assert f"{bad}: section 'odom_ingest' must hold 'ros__parameters:'; did you mean 'ros__parameters'?" == message


def test_a_layered_override_of_another_type_is_an_error_naming_both_files_and_the_parameter(write):
    first = write("first.yaml", "mppi_controller:\n  ros__parameters:\n    mppi: {samples: 600}\n"
                                "    cost: {v_ref: 4.0}\n")
    second = write("second.yaml", "mppi_controller:\n  ros__parameters:\n    mppi: {samples: [64]}\n"
                                  "    cost: {v_ref: 5}\n")
    found = problems(first, second)
    assert len(found) == 2, found
    assert found[0].startswith(f"{second}: section 'mppi_controller', parameter 'mppi.samples': integer list [64] "
                               f"here but integer 600 in {first}")
    assert "this override would be lost: give it as integer" in found[0]
    assert "parameter 'cost.v_ref': integer 5 here but double 4.0" in found[1]
    # one file alone may say 5 (the node takes it as 5.0); layered over a double, write it as one
    assert found[1].endswith("give it as double (5.0, not 5)")
    check_files([first, write("third.yaml", "mppi_controller:\n  ros__parameters:\n    mppi: {samples: 64}\n")])


def test_a_value_and_a_block_of_the_same_name_in_two_files_is_an_error(write):
    first = write("first.yaml", "mppi_controller:\n  ros__parameters:\n    cost: {v_ref: 4.0}\n")
    second = write("second.yaml", "mppi_controller:\n  ros__parameters:\n    cost: 4.0\n")
    (message,) = problems(first, second)
    assert f"{second}: section 'mppi_controller': parameter 'cost' here, but 'cost.v_ref' in {first}" in message


def test_unreadable_and_malformed_files_name_the_file_and_the_line(write, tmp_path):
    (message,) = problems(tmp_path / "missing.yaml")
    assert "missing.yaml: cannot read it" in message
    bad = write("bad.yaml", "odom_ingest:\n  ros__parameters:\n    max_gap: [0.2\n")
    (message,) = problems(bad)
    assert message.startswith(f"{bad}: not valid YAML (line 4")
    (message,) = problems(write("list.yaml", "- odom_ingest\n"))
    assert "must be a mapping of node sections" in message


def test_the_params_files_of_a_command_line_in_order():
    args = ["optcar_compose", "--nodes", "a", "--ros-args", "-p", "x:=1", "--params-file", "a.yaml",
            "--params-file=b.yaml", "--", "--params-file", "not-ros.yaml"]
    assert params_files_in(args) == ["a.yaml", "b.yaml"]
    assert params_files_in(["x", "--params-file", "a.yaml"]) == []  # only after --ros-args


def test_the_command_exits_2_with_one_line_per_problem(write, capsys):
    bad = write("bad.yaml", "mppi_controler:\n  ros__parameters: {}\npwm_outptu:\n  ros__parameters: {}\n")
    assert main([str(bad)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and all(line.startswith(f"optcar: parameters: {bad}: section") for line in lines)
    assert main([str(CONFIG / "vehicle.yaml")]) == 0


def test_every_node_of_the_package_is_a_known_section():
    from optcar_ros.compose import NODES

    assert set(NODES) | {"mock_vehicle", "bag_recorder", "bag_player", "pwm_failsafe"} <= set(NODE_NAMES)


def test_vehicle_sh_checks_its_parameters_file_before_it_starts_anything(write):
    import os
    import subprocess

    bad = write("car.yaml", (CONFIG / "vehicle.yaml").read_text().replace("mppi_controller:", "mppi_controler:"))
    env = os.environ | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = subprocess.run(["bash", str(CONFIG.parents[1] / "launch_scripts" / "vehicle.sh"), "--params", str(bad)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"{bad}: section 'mppi_controler'" in proc.stderr and "did you mean 'mppi_controller'?" in proc.stderr
    assert "vehicle.sh: " not in proc.stderr  # it stopped before its first process
