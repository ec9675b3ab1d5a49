"""The output stage's failsafe: a second process that writes neutral when the output process dies or hangs.

``pwm_output``'s own watchdog covers everything upstream of it (odometry, the controller, their
processes), but not its own death: a SIGKILL, a segfault or an OOM kill of the process that holds the
PWM backend leaves the last pulses on the wire (1.80 ms on the bench: full throttle for the car). So the
output process starts a small failsafe process of its own (``FailsafeLink``) that

- holds the backend's neutral (a ``NeutralWriter``: the sysfs duty-cycle files, the PCA9685's registers
  or the ``/optcar/pwm`` topic), opened before the output stage drives;
- reads a heartbeat from the output process through a pipe: one ``HEARTBEAT`` record (the stamp of the
  last command, in ns) on every tick of its steady-clock timer;
- writes neutral as soon as the pipe reaches end-of-file (the kernel closes it when the output process
  dies, however it dies) or no heartbeat came for ``timeout`` seconds (a hung or stopped process), and
  keeps writing it every ``resend_s``;
- after the output process has died, holds neutral for ``hold_s`` seconds and exits (a hardware PWM
  keeps its last duty, which is now neutral); after a hang it re-arms when the heartbeat comes back;
- exits at once on the ``BYE`` record of a clean shutdown, when the output process has written neutral
  itself.

The pipe is kernel-managed, so the death is seen within microseconds and without DDS. The failsafe runs
in a session of its own, so a signal to the output's process group (Ctrl-C in a terminal, a group kill)
does not take it along, and it ignores SIGINT. ``FailsafeMonitor`` is the decision logic on an injected
clock; ``run_failsafe`` is its loop over the pipe, and ``main`` the process for the hardware backends
(``python -m optcar_core.stack.failsafe``). No ROS import here: ``optcar_ros.failsafe`` is the same
process with the ``/optcar/pwm`` topic writer added, and the one that pwm_output starts.

What no software covers: the whole computer stopping (power loss, a kernel hang) while the PWM
hardware keeps pulsing; that needs a failsafe on the receiver or the ESC (docs/deployment.md).
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from ..config import bounded, check_bounds

__all__ = ["HEARTBEAT", "BYE", "FailsafeConfig", "Event", "Decision", "FailsafeMonitor", "NeutralWriter",
           "run_failsafe", "ignore_interrupts", "FailsafeLink", "FailsafeError", "failsafe_command",
           "open_hardware_writer", "main"]

HEARTBEAT = struct.Struct("<q")  # the stamp of the last command in ns (0: none yet); atomic in a pipe
BYE = -1                          # a clean shutdown: the output process wrote neutral itself
READY = b"ready\n"                # the failsafe's one line on stdout once its writer is open


class FailsafeError(RuntimeError):
    """The failsafe process could not be started or armed; the message says why."""


@dataclass(frozen=True)
class FailsafeConfig:
    """The failsafe's times; pwm_output declares its watchdog_timeout, neutral_resend and failsafe_hold
    parameters with these bounds."""

    # [s] no heartbeat for this long: neutral (pwm_output passes its watchdog_timeout)
    timeout: float = bounded(0.1, 0.001, 10.0)
    resend_s: float = bounded(0.1, 0.001, 10.0)  # [s] while holding neutral, write it again this often
    hold_s: float = bounded(1.0, 0.0, 60.0)      # [s] after the output process died, hold neutral this long, then exit

    def __post_init__(self) -> None:
        check_bounds(self)


class Event(enum.Enum):
    DIED = "the output process died"          # end-of-file on the heartbeat pipe
    HUNG = "the output process stopped beating"
    BACK = "the output process beats again"
    BYE = "the output process shut down cleanly"


@dataclass(frozen=True)
class Decision:
    write_neutral: bool = False   # write neutral now
    done: bool = False            # exit now
    event: Event | None = None    # what changed, to log once


class FailsafeMonitor:
    """What the failsafe does, given the heartbeat records, the pipe's end and the time.

    States: armed (beats arrive), holding (a hang: neutral every ``resend_s`` until a beat comes back)
    and dead (end-of-file: neutral every ``resend_s`` for ``hold_s``, then done). Before the first beat
    the timeout counts from construction, so an output process that never beats is covered too.
    """

    def __init__(self, config: FailsafeConfig, now: float):
        self.config = config
        self.last_beat = now
        self.last_stamp_ns = 0
        self.holding = False
        self.died_at: float | None = None
        self._last_write = -math.inf
        self.writes = 0

    def beat(self, stamp_ns: int) -> None:
        if stamp_ns > 0:
            self.last_stamp_ns = stamp_ns

    def update(self, now: float, *, beats: Sequence[int] = (), eof: bool = False) -> Decision:
        """Feed the records read since the last call (``beats``) and whether the pipe ended."""
        if BYE in beats:
            return Decision(done=True, event=Event.BYE)
        event = None
        if beats:
            for stamp in beats:
                self.beat(stamp)
            self.last_beat = now
            if self.holding and self.died_at is None:
                self.holding = False
                event = Event.BACK
        if eof and self.died_at is None:
            self.died_at = now
            self.holding = True
            self._last_write = -math.inf
            event = Event.DIED
        elif not self.holding and now - self.last_beat > self.config.timeout:
            self.holding = True
            self._last_write = -math.inf
            event = Event.HUNG
        if self.died_at is not None and now - self.died_at >= self.config.hold_s \
                and self._last_write > -math.inf:
            return Decision(done=True, event=event)
        write = self.holding and now - self._last_write >= self.config.resend_s
        if write:
            self._last_write = now
            self.writes += 1
        return Decision(write_neutral=write, event=event)

    def wait(self, now: float) -> float:
        """Seconds until ``update`` may decide something new without input."""
        if self.holding:
            due = self._last_write + self.config.resend_s
            if self.died_at is not None:
                due = min(due, self.died_at + self.config.hold_s)
        else:
            due = self.last_beat + self.config.timeout
        return min(max(due - now, 0.0) + 1e-4, self.config.timeout)


class NeutralWriter(Protocol):
    """The failsafe's own handle on the output: opened before the output stage drives."""

    def write_neutral(self, stamp_ns: int) -> None:
        """Put both channels to neutral now (``stamp_ns``: the last command's stamp, for a topic)."""

    def close(self) -> None:
        """Release the handle (without writing)."""


def run_failsafe(fd: int, writer: NeutralWriter, config: FailsafeConfig, *,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] = print) -> int:
    """The failsafe's loop over the heartbeat pipe's read end ``fd``; returns the exit status (0)."""
    monitor = FailsafeMonitor(config, clock())
    pending = b""
    eof = False
    while True:
        readable, _, _ = select.select([] if eof else [fd], [], [], monitor.wait(clock()))
        beats: list[int] = []
        if readable:
            try:
                chunk = os.read(fd, 4096 * HEARTBEAT.size)
            except OSError as exc:
                if exc.errno in (errno.EINTR, errno.EAGAIN):
                    continue
                chunk = b""
            if not chunk:
                eof = True
            pending += chunk
            whole = len(pending) - len(pending) % HEARTBEAT.size
            beats = [v for (v,) in HEARTBEAT.iter_unpack(pending[:whole])]
            pending = pending[whole:]
        decision = monitor.update(clock(), beats=beats, eof=eof)
        # Neutral first, the log line after: a log that blocks (a full pipe) or fails must never delay it.
        if decision.write_neutral:
            try:
                writer.write_neutral(monitor.last_stamp_ns)
            except Exception as exc:  # keep trying: the next resend may get through
                log(f"failsafe: writing neutral failed: {type(exc).__name__}: {exc}")
        if decision.event is not None:
            if decision.event is Event.BACK:
                log(f"failsafe: {decision.event.value}; armed again")
            elif decision.event is not Event.BYE:
                log(f"failsafe: {decision.event.value}: neutral written"
                    + (f", held {config.hold_s} s" if decision.event is Event.DIED else ""))
        if decision.done:
            if decision.event is not Event.BYE:
                log(f"failsafe: neutral written {monitor.writes} time(s); exiting")
            return 0


def ignore_interrupts() -> None:
    """The failsafe outlives its output process: Ctrl-C is for that one (SIGTERM still ends it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class FailsafeLink:
    """The output process's end: starts the failsafe process, beats, and says goodbye.

    ``command`` is the failsafe's command line without its two arguments; ``--heartbeat-fd N`` and
    ``--config JSON`` (``config`` plus the ``FailsafeConfig`` fields) are appended. The constructor
    returns once the failsafe has printed ``ready`` (its writer is open), or raises ``FailsafeError``
    after ``ready_timeout`` seconds. ``beat`` never blocks: a full pipe (a stuck failsafe) drops beats.
    """

    def __init__(self, command: Sequence[str], config: Mapping[str, Any], failsafe: FailsafeConfig, *,
                 ready_timeout: float = 60.0, env: Mapping[str, str] | None = None):
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        payload = json.dumps({**config, **dataclasses.asdict(failsafe)})
        try:
            self.process = subprocess.Popen([*command, "--heartbeat-fd", str(read_fd), "--config", payload],
                                            pass_fds=(read_fd,), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                            start_new_session=True, env=None if env is None else dict(env))
        except OSError as exc:
            os.close(read_fd)
            os.close(write_fd)
            raise FailsafeError(f"cannot start the failsafe process {command[0]!r}: {exc}") from exc
        os.close(read_fd)
        self._fd: int | None = write_fd
        self.pid = self.process.pid
        self.status: int | None = None
        try:
            self._wait_ready(ready_timeout)
        except BaseException:
            self.close(bye=False)
            self.process.kill()
            self.process.wait()
            raise

    def _wait_ready(self, timeout: float) -> None:
        out = self.process.stdout
        assert out is not None
        deadline = time.monotonic() + timeout
        got = b""
        while not got.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise FailsafeError(f"the failsafe process (pid {self.pid}) was not ready within {timeout} s")
            readable, _, _ = select.select([out], [], [], min(left, 0.5))
            if readable:
                chunk = os.read(out.fileno(), 64)
                if not chunk:
                    code = self.process.wait()
                    raise FailsafeError(f"the failsafe process (pid {self.pid}) exited with status {code} before it "
                                        f"was ready (its error is in the log above)")
                got += chunk
        out.close()
        if got != READY:
            raise FailsafeError(f"the failsafe process (pid {self.pid}) said {got!r} instead of {READY!r}")

    def beat(self, stamp_ns: int) -> bool:
        """One heartbeat; False when it could not be written (the failsafe is gone or stuck)."""
        if self._fd is None:
            return False
        try:
            os.write(self._fd, HEARTBEAT.pack(max(0, int(stamp_ns))))
            return True
        except BlockingIOError:
            return False
        except OSError:  # EPIPE: the failsafe has gone
            return False

    @property
    def closed(self) -> bool:
        return self._fd is None

    def alive(self) -> bool:
        """The failsafe process still runs (its exit status is kept in ``status``)."""
        if self.status is None:
            self.status = self.process.poll()
        return self.status is None

    def close(self, *, bye: bool = True) -> None:
        """Tell the failsafe that neutral is written (``bye``), and close the pipe (idempotent)."""
        if self._fd is None:
            return
        if bye:
            try:
                os.set_blocking(self._fd, True)
                os.write(self._fd, HEARTBEAT.pack(BYE))
            except OSError:
                pass
        os.close(self._fd)
        self._fd = None


def failsafe_command(module: str = "optcar_core.stack.failsafe") -> list[str]:
    """``python -m module`` with this interpreter, for ``FailsafeLink``."""
    return [sys.executable, "-m", module]


def open_hardware_writer(config: Mapping[str, Any]) -> NeutralWriter:
    """The hardware neutral writer that ``config`` names (``backend``: sysfs or pca9685, ``options``)."""
    from ..hardware import open_neutral_writer

    return open_neutral_writer(config.get("backend"), **dict(config.get("options", {})))


def _log(line: str) -> None:
    """One line on stderr (the output process's log); a stderr that is gone does not stop the failsafe."""
    try:
        print(f"[pwm_failsafe {os.getpid()}] {line}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def main(argv: Sequence[str] | None = None,
         open_writer: Callable[[Mapping[str, Any]], NeutralWriter] = open_hardware_writer) -> int:
    """The failsafe process: ``--heartbeat-fd N --config JSON`` (what ``FailsafeLink`` passes). It arms
    (``open_writer(config)``), prints ``ready`` on stdout and runs ``run_failsafe``; exit 2 if it cannot
    arm, with the reason on stderr (the output process then refuses to start)."""
    import argparse

    parser = argparse.ArgumentParser(prog="pwm_failsafe", description="the output stage's second path to neutral")
    parser.add_argument("--heartbeat-fd", type=int, required=True, help="read end of the heartbeat pipe")
    parser.add_argument("--config", required=True, help="JSON: backend, options, topic, neutral + FailsafeConfig")
    args = parser.parse_args(argv)
    ignore_interrupts()
    try:
        config = json.loads(args.config)
        names = {f.name for f in dataclasses.fields(FailsafeConfig)}
        failsafe = FailsafeConfig(**{k: v for k, v in config.items() if k in names})
        writer = open_writer(config)
    except Exception as exc:  # noqa: BLE001 - every reason not to arm is reported the same way
        _log(f"error: cannot arm: {type(exc).__name__}: {exc}")
        return 2
    try:
        sys.stdout.flush()
        os.write(1, READY)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)  # nobody reads the pipe from now on: it must never fill up
        os.close(devnull)
        _log(f"armed: {config.get('backend')} neutral, heartbeat timeout {failsafe.timeout} s, "
             f"hold {failsafe.hold_s} s after the output process dies")
        return run_failsafe(args.heartbeat_fd, writer, failsafe, log=_log)
    finally:
        writer.close()


if __name__ == "__main__":
    raise SystemExit(main())
