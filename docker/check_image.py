"""The image's build-time check: what can be asserted before the image ever runs on a car.

    python3 check_image.py --target {jetson,x86_64}

Run by the Dockerfile's runtime stage with ROS and the workspace sourced. It fails the build (exit 1,
one line per problem) unless:
- torch imports, works with numpy (``torch.from_numpy``: an extension built against another numpy
  ABI fails here, not on the car), and on the Jetson is a CUDA build (``torch.backends.cuda.is_built``).
  Whether CUDA is *available* is not asserted: a build sees no GPU unless the Docker daemon's default
  runtime is nvidia; ``--runtime nvidia`` provides it at run time, where docs/deployment.md checks it.
- rclpy imports with its C extension and the RMW library, and a message round-trips through
  serialisation (``rclpy.serialization``), which needs the type support libraries;
- every module that a console script of optcar_ros points at (every node, the recorder, the player,
  the health check) imports, as do the Python dependencies the nodes load lazily.
The first line printed names the Python, torch, CUDA build and ROS distribution, for the build log.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from importlib.metadata import distribution

LAZY = ("rosbags", "mcap", "scipy", "matplotlib", "yaml", "tqdm", "smbus2")


def problems(target: str) -> list[str]:
    out: list[str] = []
    try:
        import numpy as np
        import torch

        torch.from_numpy(np.zeros(3, dtype=np.float32)).sum().item()
        cuda = torch.version.cuda
        print(f"check_image: Python {sys.version.split()[0]}, torch {torch.__version__} (CUDA build: {cuda}), "
              f"numpy {np.__version__}, ROS {os.environ.get('ROS_DISTRO', '?')}")
        if target == "jetson" and not torch.backends.cuda.is_built():
            out.append(f"torch {torch.__version__} is not a CUDA build: "
                       "the Jetson needs NVIDIA's wheel (TORCH_INDEX_URL)")
    except Exception as exc:  # noqa: BLE001 - every failure is reported, none stops the others
        out.append(f"torch: {type(exc).__name__}: {exc}")
    try:
        from rclpy.serialization import deserialize_message, serialize_message
        from std_msgs.msg import String

        if deserialize_message(serialize_message(String(data="optcar")), String).data != "optcar":
            out.append("rclpy: a std_msgs/String did not survive serialisation")
    except Exception as exc:  # noqa: BLE001
        out.append(f"rclpy: {type(exc).__name__}: {exc}")
    scripts = [ep for ep in distribution("optcar_ros").entry_points if ep.group == "console_scripts"]
    if not scripts:
        out.append("optcar_ros has no console scripts: the workspace is not installed")
    for module in sorted({ep.module for ep in scripts} | set(LAZY)):
        try:
            importlib.import_module(module)
        except Exception as exc:  # noqa: BLE001
            out.append(f"import {module}: {type(exc).__name__}: {exc}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", choices=("jetson", "x86_64"), required=True)
    found = problems(parser.parse_args(argv).target)
    for line in found:
        print(f"check_image: {line}", file=sys.stderr)
    print(f"check_image: {'FAILED' if found else 'ok'}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
