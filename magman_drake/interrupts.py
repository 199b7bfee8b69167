"""SIGINT, SIGTERM and SIGHUP end the magman command the same way.

``magman`` installs :data:`GUARD` (a :class:`SignalGuard`) for the whole command.  The first
of these signals raises :class:`Interrupted` (a KeyboardInterrupt, so every path that
already cleans up after Ctrl+C - coils off, emulator stopped, partial log kept - handles
it) in the main thread; the exit status is ``128 + signum`` (SIGHUP 129, SIGINT 130,
SIGTERM 143).  Later signals never raise: they are noted on stderr while the command
finishes switching the coils off and writing its report.  Inside ``GUARD.deferred()`` (the
clean-up after a real-time run) even the first signal only records itself; the command
then ends with its status after the clean-up (:meth:`SignalGuard.pending`).
"""

import contextlib
import os
import signal
import sys

SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_status(signum: int) -> int:
    """The shell's convention for a command ended by a signal: 128 + signum."""
    return 128 + int(signum)


class Interrupted(KeyboardInterrupt):
    """The command was asked to stop by ``signum``; ``fault`` is ``"signal SIGTERM"`` etc."""

    def __init__(self, signum: int = signal.SIGINT):
        self.signum = int(signum)
        self.name = signal_name(self.signum)
        self.fault = f"signal {self.name}"
        self.exit_status = exit_status(self.signum)
        super().__init__(self.fault)


def _note(msg: str) -> None:
    # os.write, not print: the handler may run while the main thread is inside a print
    try:
        os.write(2, (msg + "\n").encode())
    except OSError:
        pass


class SignalGuard:
    """The handlers of :data:`SIGNALS` (see the module docstring)."""

    def __init__(self):
        self.received = None  # the first signal number
        self.raised = False
        self._defer = 0
        self._saved = None

    def install(self):
        """Install the handlers (main thread only); returns self.  ``uninstall()`` restores the old ones."""
        self.received, self.raised, self._defer = None, False, 0
        self._saved = {s: signal.getsignal(s) for s in SIGNALS}
        for s in SIGNALS:
            signal.signal(s, self._handle)
        return self

    def uninstall(self):
        if self._saved:
            for s, h in self._saved.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)
        self._saved = None

    def __enter__(self):
        return self.install()

    def __exit__(self, *exc):
        self.uninstall()
        return False

    def _handle(self, signum, frame):
        name = signal_name(signum)
        if self.received is None:
            self.received = signum
            if self._defer == 0:
                self.raised = True
                raise Interrupted(signum)
            _note(f"magman: {name} received: finishing the clean-up (coils off, report) first")
        else:
            _note(f"magman: {name} received again: still switching the coils off and writing the report")

    @contextlib.contextmanager
    def deferred(self):
        """Signals inside this block are recorded, not raised (the clean-up must finish)."""
        self._defer += 1
        try:
            yield self
        finally:
            self._defer -= 1

    def pending(self):
        """An Interrupted for a signal that was recorded but not raised, else None."""
        if self.received is not None and not self.raised:
            return Interrupted(self.received)
        return None


GUARD = SignalGuard()


@contextlib.contextmanager
def signals_blocked_for_children():
    """Block SIGINT, SIGTERM and SIGHUP in this thread while child processes are started.

    A child inherits the blocked mask across exec: multiprocessing's resource tracker (which
    ignores SIGINT and SIGTERM itself, but not SIGHUP: a closing terminal killed it, and the
    parent's later unregister calls then printed KeyError tracebacks from a fresh tracker)
    never receives them, and the emulator child is shielded until it ignores them itself.
    A signal arriving meanwhile stays pending for this process and is handled after the block.
    """
    sigs = set(SIGNALS)
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def spawn_without_main():
    """Hide ``__main__``'s file and spec while starting a spawn child.

    The child then does not re-run the parent's main script (which would start
    a second emulator from a script without an ``if __name__ == "__main__"``
    guard, and costs the import of the CLI or pytest); its target and
    arguments live in importable package modules.
    """
    main = sys.modules.get("__main__")
    saved = {a: main.__dict__[a] for a in ("__spec__", "__file__") if main is not None and a in main.__dict__}
    try:
        if main is not None:
            main.__dict__.pop("__file__", None)
            main.__dict__["__spec__"] = None
        yield
    finally:
        if main is not None:
            main.__dict__.pop("__spec__", None)
            main.__dict__.update(saved)
