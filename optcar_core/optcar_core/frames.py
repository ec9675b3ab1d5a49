"""The stack's coordinate frames: their default names and the check that a message is in the right one.

The pose of the car, the reference, ``~/plan`` and ``~/rollouts`` are all in one world frame, the
*odom* frame (REP-105's ``odom``: continuous, the localiser's); velocities are in the *base* frame
(the car's body, REP-105's ``base_link``). The names are parameters of the nodes
(``frame_id`` / ``child_frame_id``); these are their defaults, in one place.

The pip ROS install this project builds against has no tf2, so nothing is transformed: data in
another frame is refused with an error naming both frames (``check_frame``). On a full ROS install a
tf2 listener could transform a path into the odom frame before it reaches the controller.
No ROS import here.
"""

from __future__ import annotations

__all__ = ["ODOM_FRAME", "BASE_FRAME", "FrameError", "check_frame"]

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"


class FrameError(ValueError):
    """Data expressed in a frame other than the one the stack works in."""


def check_frame(got: str, expected: str, what: str) -> None:
    """Raise ``FrameError`` unless ``got == expected``; an empty ``expected`` accepts any frame.

    ``what`` names the data (``"/optcar/reference path"``, a file name); the message names both frames
    and says what to do, since nothing here can transform between them (no tf2)."""
    if expected and got != expected:
        raise FrameError(f"{what} is in frame {got!r}, but the stack's odom frame is {expected!r} "
                         f"(parameter frame_id); no tf2 here to transform it: express it in {expected!r} "
                         f"or set frame_id to {got!r}")
