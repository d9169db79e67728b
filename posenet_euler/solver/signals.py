"""Caffe's SignalHandler: SIGINT / SIGHUP (and here SIGTERM) become solver actions.

The handler only records that a signal arrived; the solver asks for the pending action between
iterations (and between test batches), as Caffe's ``GetRequestedAction`` does, so a snapshot is never
taken in the middle of an update.  A second SIGINT while the first is still pending interrupts at
once (KeyboardInterrupt), so a hung run can still be stopped from the keyboard.
"""
from __future__ import annotations

import enum
import signal
import threading

from ..errors import ConfigError


class SolverAction(enum.Enum):
    NONE = "none"
    STOP = "stop"
    SNAPSHOT = "snapshot"


EFFECTS = tuple(a.value for a in SolverAction)


def parse_effect(value: str, flag: str = "signal effect") -> SolverAction:
    try:
        return SolverAction(value)
    except ValueError:
        raise ConfigError(f"invalid {flag} '{value}' (use one of: {', '.join(EFFECTS)})") from None


class SignalHandler:
    """Install with ``with SignalHandler(...) as h: solver.set_action_function(h.requested_action)``.

    Defaults follow ``caffe train``: SIGINT stops (the solver then writes its after-train
    snapshot), SIGHUP snapshots and continues; SIGTERM does what SIGINT does unless told otherwise.
    """

    def __init__(self, sigint_effect="stop", sighup_effect="snapshot", sigterm_effect=None):
        self.actions = {
            signal.SIGINT: parse_effect(str(sigint_effect), "--sigint_effect"),
            signal.SIGHUP: parse_effect(str(sighup_effect), "--sighup_effect"),
        }
        term = sigint_effect if sigterm_effect is None else sigterm_effect
        self.actions[signal.SIGTERM] = parse_effect(str(term), "sigterm effect")
        self._pending: set[int] = set()
        self._old: dict[int, object] = {}

    def _handle(self, signum, frame):
        if signum == signal.SIGINT and signum in self._pending:
            raise KeyboardInterrupt
        if self.actions.get(signum, SolverAction.NONE) is not SolverAction.NONE:
            self._pending.add(signum)

    def requested_action(self) -> SolverAction:
        """The pending action, cleared once returned (Caffe checks SIGHUP before SIGINT)."""
        for signum in (signal.SIGHUP, signal.SIGINT, signal.SIGTERM):
            if signum in self._pending:
                self._pending.discard(signum)
                return self.actions[signum]
        return SolverAction.NONE

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for signum in self.actions:
                self._old[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc):
        for signum, old in self._old.items():
            signal.signal(signum, old)
        self._old.clear()
        return False
