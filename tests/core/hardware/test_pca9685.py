import errno
import math
import sys
import types

import pytest
from numpy.testing import assert_allclose

from optcar_core.control.pwm import PulseRange, Pulses
from optcar_core.hardware import HardwareError, PwmBackend, open_backend
from optcar_core.hardware.pca9685 import PCA9685, PCA9685Config, prescale_for


class FakeBus:
    """An SMBus stand-in holding a PCA9685's registers. ``log`` records writes as ("byte", reg, value)
    or ("block", reg, [bytes]); registers in ``fail`` raise OSError; another address does not answer."""

    def __init__(self, number=1, *, address=0x40, ignore=()):
        self.number, self.address = number, address
        self.regs = {0x00: 0x11, 0xFE: 0x1E}  # power-on MODE1 (SLEEP | ALLCALL) and PRE_SCALE (200 Hz)
        self.log, self.fail, self.ignore, self.closed = [], set(), set(ignore), False

    def _io(self, addr, reg):
        if addr != self.address:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        if reg in self.fail:
            raise OSError(errno.EIO, "Input/output error")

    def write_byte_data(self, addr, reg, value):
        self._io(addr, reg)
        self.log.append(("byte", reg, value))
        if reg not in self.ignore:
            self.regs[reg] = value

    def read_byte_data(self, addr, reg):
        self._io(addr, reg)
        return self.regs.get(reg, 0)

    def write_i2c_block_data(self, addr, reg, data):
        self._io(addr, reg)
        self.log.append(("block", reg, list(data)))
        for i, b in enumerate(data):
            self.regs[reg + i] = b

    def close(self):
        self.closed = True


# 1500 us at the real 50 Hz: ticks = 1500e-6 * 25e6 / (4096 * 122) * 4096 = 37500 / 122 = 307.38 -> 307
# = 0x133: ON_L ON_H OFF_L OFF_H = 0x00 0x00 0x33 0x01
NEUTRAL = [0x00, 0x00, 0x33, 0x01]


def test_prescale_and_actual_frequency_by_hand():
    # 25e6 / (4096 * 50) = 122.07 -> round 122, minus 1 = 121; 60 Hz: 101.73 -> 102 - 1 = 101
    assert prescale_for(50.0) == 121 and prescale_for(60.0) == 101
    config = PCA9685Config()
    assert config.prescale == 121
    assert_allclose(config.actual_frequency_hz, 25e6 / (4096 * 122))   # 50.0288 Hz
    assert_allclose(config.actual_frequency_hz, 50.0288, atol=1e-4)


def test_init_sequence_writes_the_datasheet_registers_in_order():
    bus = FakeBus()
    pwm = PCA9685(PCA9685Config(), bus=bus, sleep=lambda s: None)
    assert isinstance(pwm, PwmBackend)
    assert bus.log == [("byte", 0x00, 0x30),          # MODE1 = SLEEP | AI
                       ("byte", 0xFE, 121),           # PRE_SCALE while asleep
                       ("byte", 0x01, 0x04),          # MODE2 = OUTDRV (totem pole)
                       ("block", 0x06, NEUTRAL),      # LED0 (ESC) neutral
                       ("block", 0x0A, NEUTRAL),      # LED1 (servo) neutral, 0x06 + 4
                       ("byte", 0x00, 0x20),          # wake
                       ("byte", 0x00, 0xA0)]          # RESTART | AI
    assert bus.regs[0xFE] == 121 and not bus.closed


def test_write_exact_bytes_clamping_and_only_on_change():
    bus = FakeBus()
    pwm = PCA9685(PCA9685Config(esc_channel=3, servo_channel=7), bus=bus, sleep=lambda s: None)
    bus.log.clear()
    # 2000 us: 50000 / 122 = 409.84 -> 410 = 0x19A; 1000 us: 25000 / 122 = 204.92 -> 205 = 0xCD
    pwm.write(Pulses(2000.0, 1000.0))
    assert bus.log == [("block", 0x06 + 4 * 3, [0, 0, 0x9A, 0x01]), ("block", 0x06 + 4 * 7, [0, 0, 0xCD, 0x00])]
    bus.log.clear()
    pwm.write(Pulses(2000.0, 1000.0))       # unchanged
    pwm.write(Pulses(2000.5, 1000.0))       # 2000.5 us -> 410.0 ticks: same tick count, no write
    assert bus.log == []
    # 30 000 us is beyond the 4095-tick period end -> 4095 = 0xFFF; -100 us -> 0; NaN -> neutral (307)
    pwm.write(Pulses(30_000.0, -100.0))
    pwm.write(Pulses(math.nan, -100.0))
    assert bus.log == [("block", 0x12, [0, 0, 0xFF, 0x0F]), ("block", 0x22, [0, 0, 0, 0]),
                       ("block", 0x12, NEUTRAL)]
    assert pwm.ticks(1500.0) == 307


def test_close_drives_neutral_then_optionally_full_off_and_closes_the_bus():
    bus = FakeBus()
    pwm = PCA9685(PCA9685Config(), bus=bus, sleep=lambda s: None)
    pwm.write(Pulses(1700.0, 1300.0))
    bus.log.clear()
    pwm.close()
    assert bus.log == [("block", 0x06, NEUTRAL), ("block", 0x0A, NEUTRAL)] and bus.closed
    pwm.close()  # idempotent
    with pytest.raises(HardwareError, match="closed"):
        pwm.write(Pulses(1500.0, 1500.0))

    bus = FakeBus()
    pwm = PCA9685(PCA9685Config(full_off_on_close=True), bus=bus, sleep=lambda s: bus.log.append(("sleep", s)))
    pwm.write(Pulses(1700.0, 1300.0))
    bus.log.clear()
    pwm.close()
    # neutral held 60 ms, then full off: bit 4 of LEDn_OFF_H
    assert bus.log == [("block", 0x06, NEUTRAL), ("block", 0x0A, NEUTRAL), ("sleep", 0.06),
                       ("block", 0x06, [0, 0, 0, 0x10]), ("block", 0x0A, [0, 0, 0, 0x10])] and bus.closed


def test_io_errors_name_bus_address_and_channel():
    bus = FakeBus(number=1)
    pwm = PCA9685(PCA9685Config(), bus=bus, sleep=lambda s: None)
    bus.fail.add(0x0A)
    with pytest.raises(HardwareError) as info:
        pwm.write(Pulses(1500.0, 1700.0))
    message = str(info.value)
    assert "I2C bus 1" in message and "address 0x40" in message and "channel 1 (LED1_ON_L 0x0a)" in message
    assert isinstance(info.value.__cause__, OSError)
    # close still tries the other channel and the bus, then reports the failure
    bus.log.clear()
    with pytest.raises(HardwareError, match="channel 1"):
        pwm.close()
    assert bus.log == [("block", 0x06, NEUTRAL)] and bus.closed


def test_no_device_at_the_address_fails_at_open_and_closes_the_bus():
    bus = FakeBus(address=0x40)
    with pytest.raises(HardwareError) as info:
        PCA9685(PCA9685Config(bus=2, address=0x41), bus=bus, sleep=lambda s: None)
    assert "I2C bus 2" in str(info.value) and "0x41" in str(info.value) and "MODE1" in str(info.value)
    assert bus.closed


def test_a_prescale_that_does_not_read_back_is_not_a_pca9685():
    bus = FakeBus(ignore={0xFE})
    with pytest.raises(HardwareError, match="wrote 121, read back 30"):
        PCA9685(PCA9685Config(), bus=bus, sleep=lambda s: None)


def test_missing_smbus2_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "smbus2", None)
    with pytest.raises(HardwareError, match="pip install smbus2"):
        PCA9685(PCA9685Config())


def test_smbus2_is_imported_lazily_and_opens_the_configured_bus(monkeypatch):
    opened = []

    def smbus(number):
        if number == 9:
            raise FileNotFoundError(errno.ENOENT, "No such file or directory")
        opened.append(FakeBus(number))
        return opened[-1]

    monkeypatch.setitem(sys.modules, "smbus2", types.SimpleNamespace(SMBus=smbus))
    pwm = PCA9685(PCA9685Config(bus=7), sleep=lambda s: None)
    assert [b.number for b in opened] == [7] and opened[0].regs[0xFE] == 121
    pwm.close()
    assert opened[0].closed
    with pytest.raises(HardwareError, match="/dev/i2c-9: No such file"):
        PCA9685(PCA9685Config(bus=9))


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="frequency_hz = 2000.0 needs PRE_SCALE 2"):
        PCA9685Config(frequency_hz=2000.0)   # 25e6 / (4096 * 2000) = 3.05 -> 3 - 1 = 2 < 3
    with pytest.raises(ValueError, match="servo_channel must be 0..15"):
        PCA9685Config(servo_channel=16)
    with pytest.raises(ValueError, match="address"):
        PCA9685Config(address=0x80)
    with pytest.raises(ValueError, match="esc_channel and servo_channel"):
        PCA9685Config(esc_channel=1)


def test_open_backend_pca9685():
    bus = FakeBus()
    pwm = open_backend("pca9685", bus=bus, servo_channel=4, servo_pulses=PulseRange(1400.0, 1000.0, 2000.0))
    assert isinstance(pwm, PCA9685)
    # 1400 us: 35000 / 122 = 286.89 -> 287 = 0x11F
    assert ("block", 0x06 + 16, [0, 0, 0x1F, 0x01]) in bus.log
    with pytest.raises(ValueError, match="unknown option.*period_ns"):
        open_backend("pca9685", bus=bus, period_ns=20_000_000)


def test_the_failsafe_handle_writes_only_the_neutral_ticks_without_touching_the_chip_setup():
    from optcar_core.hardware import open_neutral_writer

    bus = FakeBus()
    chip = PCA9685(PCA9685Config(), bus=bus)
    chip.write(Pulses(1800.0, 1200.0))
    bus.log.clear()
    failsafe = open_neutral_writer("pca9685", bus=bus)
    failsafe.write_neutral(0)
    assert bus.log == [("block", 0x06, [0x00, 0x00, 0x33, 0x01]), ("block", 0x0A, [0x00, 0x00, 0x33, 0x01])]
    bus.fail.add(0x06)
    with pytest.raises(HardwareError, match="failsafe: PCA9685 on I2C bus 1 address 0x40, channel 0"):
        failsafe.write_neutral(0)
    assert bus.log[-1] == ("block", 0x0A, [0x00, 0x00, 0x33, 0x01])  # the other channel is still tried
    failsafe.close()
    assert bus.closed
