"""Configuration of the hardware I/O (camera, serial coil driver), part of SystemConfig.

Loaded from the ``hardware:`` section of ``systems/hardware.yaml`` and
``systems/emulated.yaml`` with ``pydrake.common.yaml.yaml_load_typed``.
"""


from dataclasses import dataclass


@dataclass
class HardwareConfig:
    """Serial coil driver and camera of the real (or emulated) platform."""

    serial_port: str = "/dev/ttyUSB0"
    baud_rate: int = 921600
