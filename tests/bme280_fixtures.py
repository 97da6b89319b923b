"""A BME280 on a fake I2C bus: the register map smbus2.SMBus would read (tests only)."""

from __future__ import annotations

import struct

# --- the reference vector ----------------------------------------------------------------------
# Temperature/pressure calibration and raw values are the worked example of the Bosch BMP280
# datasheet (BST-BMP280-DS001, section 3.12; the BME280 uses the same T/P formulas): adc_T
# 519888 -> t_fine 128422, 25.08 degC; adc_P 415148 -> 100653.27 Pa with the double-precision
# code, 25767233/256 = 100653.25 Pa with the 64-bit integer code. The humidity calibration
# (H1..H6 = 75, 362, 0, 315, 50, 30) is a typical module's; adc_H 32768 -> 71319/1024 %RH is
# Bosch's integer routine's output (independently reproduced by other drivers' test suites).
CALIB_00 = struct.pack("<HhhHhhhhhhhhBB", 27504, 26435, -1000, 36477, -10685, 3024, 2855, 140, -7,
                       15500, -14600, 6000, 0x00, 75)
CALIB_26 = bytes([0x6A, 0x01, 0x00, 0x13, 0x2B, 0x03, 0x1E])  # H2=362, H3=0, H4=315, H5=50, H6=30
DATA = bytes([0x65, 0x5A, 0xC0, 0x7E, 0xED, 0x00, 0x80, 0x00])  # adc_P 0x655AC, adc_T 0x7EED0, adc_H 0x8000


class FakeI2CBus:
    """smbus2.SMBus's two methods over a register map; records writes; can fail on demand."""

    def __init__(self, address: int = 0x76, chip_id: int = 0x60, calib00: bytes = CALIB_00,
                 calib26: bytes = CALIB_26, data: bytes = DATA) -> None:
        self.address = address
        self.regs = bytearray(256)
        self.regs[0xD0] = chip_id
        self.regs[0x88:0x88 + len(calib00)] = calib00
        self.regs[0xE1:0xE1 + len(calib26)] = calib26
        self.regs[0xF7:0xF7 + len(data)] = data
        self.writes: list[tuple[int, int]] = []
        self.fail = False
        self.closed = False

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if self.fail or i2c_addr != self.address:
            raise OSError(121, "Remote I/O error")  # what smbus2 raises on a NACK
        return list(self.regs[register:register + length])

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        if self.fail or i2c_addr != self.address:
            raise OSError(121, "Remote I/O error")
        self.writes.append((register, value))
        self.regs[register] = value

    def close(self) -> None:
        self.closed = True
