"""Real-time scheduling of the threads of a real-time run (Linux SCHED_FIFO, CPU pinning).

Priorities, highest first: the emulated platform (:data:`EMULATOR_PRIORITY`, its serial and
camera threads stand for the coils and the camera, which no other program on the machine
slows down), the control loop (:data:`CONTROL_PRIORITY`, pinned to the last allowed CPU), the
camera thread's vision (:data:`CAMERA_PRIORITY`).  The emulator's child process is pinned to
the first allowed CPU, away from the control thread.  Any other process (a second job, a
busy loop) then gets what these leave; the kernel's real-time throttling (5 % by default)
keeps the machine usable.  Where the OS refuses (no CAP_SYS_NICE, no rtprio limit, not
Linux) each request says why and changes nothing.  ``MAGMAN_REALTIME_SCHED=0`` turns every
request off.
"""

import os

EMULATOR_PRIORITY = 52
CONTROL_PRIORITY = 50
CAMERA_PRIORITY = 48


def request_realtime_scheduling(priority: int = CONTROL_PRIORITY, cpu: str = "last", role: str = "control thread"):
    """SCHED_FIFO ``priority`` for the calling thread and, if granted, pin it to one CPU.

    ``cpu``: ``"last"`` or ``"first"`` of the allowed CPUs, or None (no pinning); ``role`` names
    the thread in the description.  Returns ``(description, restore)``: what was obtained (or
    why not), and a callable that restores the previous policy and affinity.
    """
    if os.environ.get("MAGMAN_REALTIME_SCHED", "1") == "0":
        return "off (MAGMAN_REALTIME_SCHED=0)", lambda: None
    if not hasattr(os, "sched_setscheduler"):
        return "unavailable: this OS has no sched_setscheduler", lambda: None
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        old_cpus = os.sched_getaffinity(0)
    except OSError as e:
        return f"unavailable: {e.strerror or e}", lambda: None
    try:
        prio = min(int(priority), os.sched_get_priority_max(os.SCHED_FIFO))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as e:
        return (f"unavailable: SCHED_FIFO refused ({e.strerror or e}; needs CAP_SYS_NICE or an rtprio limit); "
                "no CPU pinning at normal priority"), lambda: None
    desc = f"SCHED_FIFO priority {prio}"
    pinned = None
    if cpu is not None and len(old_cpus) > 1:
        target = max(old_cpus) if cpu == "last" else min(old_cpus)
        try:
            os.sched_setaffinity(0, {target})
            pinned = target
            desc += f", {role} on CPU {target}"
        except OSError as e:
            desc += f", CPU pinning refused ({e.strerror or e})"

    def restore():
        try:
            os.sched_setscheduler(0, old_policy, old_param)
        except OSError:
            pass
        if pinned is not None:
            try:
                os.sched_setaffinity(0, old_cpus)
            except OSError:
                pass

    return desc, restore
