"""The shared defaults of the stack: one place for each fact that many modules use.

- ``DT``: the control and simulation step (s), 50 Hz. The odometry grid, the history, the models'
  steps, MPPI's steps, the simulated plant and the corpora all run on it.
- ``HISTORY``: ``M``, the history steps a model sees (5 s at ``DT``).
- ``HORIZON``: ``N``, the steps a model predicts and MPPI plans (1 s at ``DT``).
- ``SIZE_LIMITS``: the largest K, N, M and K x N that any configuration accepts.
- ``figure8_amplitude(terrain)``: the paper's figure-8 amplitude ``A`` per terrain
  (``ROAD_AMPLITUDE`` on the road, ``LOW_TRACTION_AMPLITUDE`` elsewhere).
- ``resolve_device(name, label=...)``: a torch device from a user's name ("auto": CUDA when
  available), with one error for a bad name and one for an absent CUDA.

Why here: these values used to be copied into many modules (``DT = 0.02`` in each simulator, 250 and
50 in each config), where one copy could drift from the others. Every module now imports them from
here. This module imports nothing heavy (torch only inside ``resolve_device``), so that the shell
launchers (``python -m optcar_core.defaults amplitude TERRAIN``), launch files and ROS nodes can
import it cheaply.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    import torch

__all__ = [
    "DT",
    "HISTORY",
    "HORIZON",
    "SIZE_LIMITS",
    "ROAD_AMPLITUDE",
    "LOW_TRACTION_AMPLITUDE",
    "figure8_amplitude",
    "resolve_device",
    "main",
]

DT: Final[float] = 0.02  # s: the control and simulation step (50 Hz)
HISTORY: Final[int] = 250  # M: history steps, 5 s at DT
HORIZON: Final[int] = 50  # N: horizon steps, 1 s at DT
# Upper bounds of the stack's sizes, for the records' bounds and every node's ranges: each far above what
# the car runs (K = 600, N = 50, M = 250), and each below what exhausts the memory of a Jetson or of a
# small CPU machine (mppi.samples = 1,000,000 did). ``sample_steps`` bounds K x N, one step's rollouts.
SIZE_LIMITS: Final = {"samples": 65_536, "horizon": 500, "history": 5_000, "sample_steps": 2**21}

ROAD_AMPLITUDE: Final[float] = 8.3  # m; about a 17 m horizontal span
LOW_TRACTION_AMPLITUDE: Final[float] = 15.0  # m; a 30 m span (wet grass, vegetation + dirt)


def figure8_amplitude(terrain: str) -> float:
    """The figure-8 amplitude ``A`` for a terrain: ``ROAD_AMPLITUDE`` on the road, else the
    low-traction one (the paper's test protocol). The one place for this rule: Python calls it, and
    the shell launchers ask ``python -m optcar_core.defaults amplitude TERRAIN``."""
    if not isinstance(terrain, str) or not terrain:
        raise ValueError(f"figure8_amplitude: terrain must be a non-empty name, got {terrain!r}")
    return ROAD_AMPLITUDE if terrain == "road" else LOW_TRACTION_AMPLITUDE


def resolve_device(name: str | torch.device, *, label: str = "device") -> torch.device:
    """The torch device ``name`` ("auto": CUDA when available, else the CPU); a bad name or an absent
    CUDA is a ``ValueError`` that starts with ``label``. torch is imported here, not at module level."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{label} {name!r} is not a torch device ({exc})") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{label} is {str(name)!r} but CUDA is not available here")
    return device


def main(argv: list[str] | None = None, *, prog: str = "optcar_core.defaults") -> int:
    """``python -m optcar_core.defaults amplitude TERRAIN``: print the figure-8 amplitude for a terrain
    (``figure8_amplitude``), so that the shell launchers ask this module instead of copying the rule."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or args[0] != "amplitude":
        print(f"usage: python -m {prog} amplitude TERRAIN", file=sys.stderr)
        return 2
    try:
        print(figure8_amplitude(args[1]))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
