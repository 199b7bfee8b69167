"""The emulated balls: the simulated station's physics, stepped to the times it is asked for.

:class:`EmulatorPhysics` builds model.plant.make_physics (coil driver, coil force
field, contacts, ball plant) from the SystemConfig's ``plant:`` effects and the
station's Contacts, exactly as the simulated station does, and steps it with a
Drake Simulator configured by plant.configure_simulator.  The emulator calls
``advance_to(t)`` with the wall-clock time since it started (each camera frame and
each serial read) and ``set_currents`` when a packet arrives: the currents are
held (a fixed input value) between packets.  Tests call the same methods with
chosen times.

Disturbances (a scenario's pushes and holds, model.disturbances) are part of the same
physics diagram and applied by the same driver (model.plant.physics_stepper).  Their times
count from the start of the run, which the physics learns only when it comes: until
:meth:`EmulatorPhysics.start_run` (the emulator calls it at the first set-currents packet)
the physics time runs from ``-PRE_RUN_S``, so no disturbance is reached; ``start_run`` sets
it to 0, and a push at ``time_s`` acts ``time_s`` after that packet on the emulator's wall
clock.
"""

import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from magman_drake.model.bars import XylophoneBars
from magman_drake.model.contacts import Contacts
from magman_drake.model.plant import configure_simulator, make_physics, physics_stepper

PRE_RUN_S = 1.0e6  # with disturbances, the physics time before the run starts is -PRE_RUN_S + elapsed [s]


class EmulatorPhysics:
    """M balls of the emulated platform (module docstring).

    Args:
        config: the SystemConfig (``plant:`` effects, ``control_period_s``).
        platform: the platform model.
        initial_positions: (M, 2) [m]; the balls start at rest.
        contacts: walls, bars and ball-ball contact; None: ``Contacts.from_config(config)``.
        disturbances: pushes and holds (model.disturbances), their times [s] from
            :meth:`start_run` (module docstring).

    Attributes:
        strikes: ball-bar contact onsets ``(t [s, physics time], ball, bar, approach speed [m/s])``.
        ball_contacts: the ball-ball contacts (model.contacts.BallContact, physics time).
        advance_s: wall time [s] spent in :meth:`advance_to` so far.
        advance_cpu_s: CPU time [s] of the calling threads in :meth:`advance_to` so far (the
            physics' own cost, without the time a loaded machine or the GIL keeps it waiting).
    """

    def __init__(self, config, platform, initial_positions, contacts: Contacts | None = None, disturbances=()):
        r0 = np.array(initial_positions, dtype=float).reshape(-1, 2)
        self.num_balls = m = r0.shape[0]
        x0 = np.zeros((m, 4))
        x0[:, 0], x0[:, 2] = r0[:, 0], r0[:, 1]
        self.contacts = contacts if contacts is not None else Contacts.from_config(config)
        self.disturbances = tuple(disturbances)
        builder = DiagramBuilder()
        physics = make_physics(platform, m, x0, config.plant, self.contacts, self.disturbances)
        body = builder.AddNamedSystem("physics", physics.diagram)
        builder.ExportInput(body.GetInputPort("coil_currents"), "coil_currents")
        self._monitor = None
        if self.contacts.bars:
            from types import SimpleNamespace


            rects = [SimpleNamespace(min=np.array(lo), max=np.array(hi)) for lo, hi in self.contacts.bars]
            self._monitor = builder.AddSystem(XylophoneBars(
                platform, rects, m, self.contacts.bar_restitution,
                stiffness_n_per_m=self.contacts.bar_stiffness_n_per_m))
            builder.Connect(body.GetOutputPort("ball_states"), self._monitor.GetInputPort("ball_states"))
        self.diagram = builder.Build()
        self._body = body
        self._plant = physics.systems["ball_plant"]
        self._contact_forces = physics.systems.get("contact_forces")
        self._driver = physics.systems.get("coil_driver")
        self.simulator = Simulator(self.diagram)
        configure_simulator(self.simulator, config)
        self._context = self.simulator.get_mutable_context()
        self._input = self.diagram.get_input_port(0)
        self.currents = np.zeros(platform.num_coils)
        self._input.FixValue(self._context, self.currents)
        self._step = physics_stepper(physics.systems, platform, config.plant)
        self.run_started = not self.disturbances
        if not self.run_started:
            self._context.SetTime(-PRE_RUN_S)
        self.simulator.Initialize()
        self.advance_s = 0.0
        self.advance_cpu_s = 0.0

    @property
    def t(self) -> float:
        """Physics time [s]."""
        return float(self._context.get_time())

    def start_run(self) -> None:
        """The run starts now: physics time 0, from which the disturbances' times count (no-op
        without disturbances, or when the run has started already)."""
        if self.run_started:
            return
        self.run_started = True
        self._context.SetTime(0.0)
        self.simulator.Initialize()

    def set_currents(self, currents) -> None:
        """Command the coil currents ``currents`` (K,) [A] from the present time on (held until
        the next call)."""
        if self._driver is not None:
            self._driver.hold(self._driver.GetMyMutableContextFromRoot(self._context))
        self.currents = np.array(currents, dtype=float)
        self._input.FixValue(self._context, self.currents)

    def advance_to(self, t: float) -> None:
        """Integrate with the held currents up to time ``t`` [s] (no-op for ``t`` not after the present)."""
        if t > self.t:
            t0, c0 = time.perf_counter(), time.thread_time()
            self._step(self.simulator, float(t))
            self.advance_s += time.perf_counter() - t0
            self.advance_cpu_s += time.thread_time() - c0

    def _plant_context(self):
        return self._plant.GetMyMutableContextFromRoot(self._context)

    def states(self) -> np.ndarray:
        """(M, 4) [x, xd, y, yd] [m, m/s]."""
        return self._plant_context().get_continuous_state_vector().CopyToVector().reshape(-1, 4)

    def positions(self) -> np.ndarray:
        """(M, 2) ball centres [m]."""
        return self.states()[:, [0, 2]].copy()

    def velocities(self) -> np.ndarray:
        """(M, 2) ball velocities [m/s]."""
        return self.states()[:, [1, 3]].copy()

    def set_velocities(self, v) -> None:
        """Set the balls' velocities (M, 2) [m/s] at the present time (tests, tools)."""
        s = self.states()
        s[:, [1, 3]] = np.asarray(v, float).reshape(-1, 2)
        self._plant_context().SetContinuousState(s.ravel())

    @property
    def strikes(self) -> list:
        """Ball-bar contact onsets ``(t [s], ball, bar, approach speed [m/s])`` so far."""
        if self._monitor is None:
            return []
        return [(s.time_s, s.ball, s.bar, s.speed_mps) for s in self._monitor.strikes]

    @property
    def ball_contacts(self) -> list:
        """The ball-ball contacts so far (model.contacts.BallContact; times [s] of the physics)."""
        return [] if self._contact_forces is None else self._contact_forces.ball_contacts
