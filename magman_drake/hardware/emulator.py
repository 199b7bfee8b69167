"""An emulated MagMan platform: serial protocol over a pseudo-terminal, the ball physics, camera frames.

``start_emulator(config, platform, initial_positions, contacts=...)`` starts either

* :class:`EmulatorProcess` (emulator_process; the default, ``hardware.emulator.separate_process``):
  the device in a child process, frames through shared memory; or
* :class:`Emulator` (emulator_device): the same device as threads in this process.

Either way the balls move by :class:`EmulatorPhysics` (emulator_physics): the simulated
station's physics (model.plant.make_physics with the config's ``plant:`` effects and the
station's contacts) advanced in wall-clock time with the currents of the serial packets.
"""

from magman_drake.hardware.emulator_device import Emulator
from magman_drake.hardware.emulator_physics import EmulatorPhysics
from magman_drake.hardware.emulator_process import (EmulatorProcess, EmulatorProcessError, FrameRing,
                                                    SharedFrameSource)


def start_emulator(config, platform, initial_positions, colors=None, separate_process=None, contacts=None,
                   disturbances=()):
    """Create and start the emulated platform for a SystemConfig.

    Args:
        config: the SystemConfig (``hardware:``, ``plant:``, ``control_period_s``).
        platform: the platform model.
        initial_positions: (M, 2) [m], the balls start at rest there.
        colors: ball colours (default ``hardware.vision.ball_colors``).
        separate_process: an :class:`EmulatorProcess` (default ``hardware.emulator.separate_process``),
            else an in-process :class:`Emulator`.
        contacts: the physics' model.contacts.Contacts (default from the config: walls from ``plant.walls``).
        disturbances: the scenario's pushes and holds (model.disturbances), their times [s] from
            the first set-currents packet (emulator_device).
    """
    if separate_process is None:
        separate_process = bool(getattr(config.hardware.emulator, "separate_process", True))
    if separate_process:
        return EmulatorProcess(config, platform, initial_positions, colors, contacts=contacts,
                               disturbances=disturbances)
    return Emulator(config, platform, initial_positions, colors, contacts=contacts, disturbances=disturbances).start()


__all__ = ["Emulator", "EmulatorPhysics", "EmulatorProcess", "EmulatorProcessError", "FrameRing",
           "SharedFrameSource", "start_emulator"]
