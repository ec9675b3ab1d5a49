"""optcar_core.frames: the default frame names and the check that refuses data in another frame."""

import pytest

from optcar_core.frames import BASE_FRAME, ODOM_FRAME, FrameError, check_frame
from optcar_core.stack.odometry import IngestConfig


def test_the_defaults_are_rep105s_and_the_ingest_uses_them():
    assert (ODOM_FRAME, BASE_FRAME) == ("odom", "base_link")
    assert (IngestConfig().frame_id, IngestConfig().child_frame_id) == (ODOM_FRAME, BASE_FRAME)


def test_another_frame_is_refused_naming_both_and_an_empty_expectation_accepts_any():
    check_frame("odom", "odom", "a path")
    check_frame("map", "", "a path")  # "" accepts any
    with pytest.raises(FrameError) as info:
        check_frame("map", "odom", "the /optcar/reference path")
    message = str(info.value)
    assert "the /optcar/reference path is in frame 'map'" in message and "odom frame is 'odom'" in message
    assert "no tf2" in message
