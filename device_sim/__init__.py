"""A simulator of the accelbridge board: AT90CAN128 + LIS3L02AL, firmware and transports.

The bridge's shape run backwards: truth (scenarios) -> sensor and ADC (sensor) -> firmware
emulation (firmware) -> protocol messages (board) -> transports (transports, runner).
"""
