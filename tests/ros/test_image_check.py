"""docker/check_image.py, the image's build-time check, run here: it imports rclpy and every node, so it
is a ROS test (the image itself is not built here: README)."""

from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

ROOT = Path(__file__).resolve().parents[2]


def test_the_build_time_check_imports_every_node():
    """docker/check_image.py, the image's build step, run here: torch, rclpy and every console script's
    module import (smbus2, the PCA9685 backend's, is in the image's pins but not in this environment)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_image", ROOT / "docker" / "check_image.py")
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    found = check.problems("x86_64")
    assert [p for p in found if "smbus2" not in p] == []
    assert (any("not a CUDA build" in p for p in check.problems("jetson"))
            == (not __import__("torch").backends.cuda.is_built()))

