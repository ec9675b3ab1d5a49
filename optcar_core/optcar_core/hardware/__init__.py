"""PWM hardware backends: where the ESC and servo pulse widths go on the car.

The ``pwm_output`` node computes two RC pulse widths (``Pulses``, in microseconds) and hands them to
a backend. Two talk to hardware and live here: Linux sysfs PWM (``"sysfs"``, e.g. a Jetson 40-pin
header) and a PCA9685 over I2C (``"pca9685"``). The third, the ``/optcar/pwm`` topic, is a ROS
publisher and lives in ``optcar_ros``.

Every backend drives both channels to neutral when it opens and again when it closes, and raises
``HardwareError`` with a message that names the device file, or the bus, address and channel.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from ..control.pwm import PulseRange, Pulses

__all__ = ["PwmBackend", "HardwareError", "BACKEND_KINDS", "open_backend", "open_neutral_writer"]

BACKEND_KINDS = ("sysfs", "pca9685")


class HardwareError(Exception):
    """A PWM device that is missing, refuses access or fails an I/O; the message names the device."""


@runtime_checkable
class PwmBackend(Protocol):
    def write(self, pulses: Pulses) -> None:
        """Output these pulse widths (microseconds) from now on."""

    def close(self) -> None:
        """Drive neutral where the device still answers, then release it (idempotent)."""


def _config_from_options(record: type, kind: str, options: Mapping[str, Any]) -> Any:
    fields = {f.name: f for f in dataclasses.fields(record)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"PWM backend {kind!r}: unknown option(s) {', '.join(unknown)}; "
                         f"valid: {', '.join(fields)}")
    values = {}
    for name, value in options.items():
        # Pulse ranges may come straight from YAML/ROS parameters as mappings.
        if fields[name].type in (PulseRange, "PulseRange") and isinstance(value, Mapping):
            try:
                value = PulseRange(**value)
            except TypeError as exc:
                raise ValueError(f"PWM backend {kind!r}: option {name}: {exc}") from None
        values[name] = value
    return record(**values)


def open_backend(kind: str, **options: Any) -> PwmBackend:
    """Open the backend ``kind`` ("sysfs" or "pca9685"); ``options`` are the fields of its config record
    (``SysfsPwmConfig`` or ``PCA9685Config``; a pulse range may be a mapping of ``PulseRange`` fields).
    The PCA9685 also takes ``bus`` (an ``smbus2.SMBus``-like object). Unknown kinds and options raise
    ``ValueError``; device failures raise ``HardwareError``."""
    if kind == "sysfs":
        from .sysfs_pwm import SysfsPwm, SysfsPwmConfig
        return SysfsPwm(_config_from_options(SysfsPwmConfig, kind, options))
    if kind == "pca9685":
        from .pca9685 import PCA9685, PCA9685Config
        bus = options.pop("bus", None)
        return PCA9685(_config_from_options(PCA9685Config, kind, options), bus=bus)
    hint = " (the 'topic' backend is the /optcar/pwm publisher in optcar_ros)" if kind == "topic" else ""
    raise ValueError(f"unknown PWM backend kind {kind!r}; valid: {', '.join(BACKEND_KINDS)}{hint}")


def open_neutral_writer(kind: str | None, **options: Any) -> Any:
    """The failsafe's handle on the backend ``kind`` (``SysfsNeutral`` or ``PCA9685Neutral``): the same
    options as ``open_backend``, and a ``write_neutral(stamp_ns)`` that touches nothing but neutral."""
    if kind == "sysfs":
        from .sysfs_pwm import SysfsNeutral, SysfsPwmConfig
        return SysfsNeutral(_config_from_options(SysfsPwmConfig, kind, options))
    if kind == "pca9685":
        from .pca9685 import PCA9685Config, PCA9685Neutral
        bus = options.pop("bus", None)
        return PCA9685Neutral(_config_from_options(PCA9685Config, kind, options), bus=bus)
    raise ValueError(f"unknown PWM backend kind {kind!r}; valid: {', '.join(BACKEND_KINDS)}")
