"""The faults switched on in a wire-level emulator (serial, Modbus, encoder): which, with what
parameters, for how many more answers."""

from __future__ import annotations

import threading


class FaultBook:
    """Faults by name: ``{"count": answers left or None, **params}``. ``known``: the names the
    emulator implements; ``lock``: the emulator's own lock (the book and the emulator's state
    change together)."""

    def __init__(self, known: tuple[str, ...], lock=None):
        self.known = tuple(known)
        self.lock = lock if lock is not None else threading.RLock()
        self._on: dict[str, dict] = {}

    def inject(self, fault: str, count: int | None = None, **params) -> None:
        """Turn ``fault`` on for the next ``count`` answers (None: until :meth:`clear`)."""
        if fault not in self.known:
            raise ValueError(f"unknown fault {fault!r} (known: {', '.join(self.known)})")
        with self.lock:
            self._on[fault] = {"count": count, **params}

    def clear(self, fault: str | None = None) -> None:
        """Turn one fault (or all) off."""
        with self.lock:
            if fault is None:
                self._on.clear()
            else:
                self._on.pop(fault, None)

    def take(self, fault: str) -> dict | None:
        """The parameters of ``fault`` if it applies to this answer (consuming one count)."""
        with self.lock:
            f = self._on.get(fault)
            if f is None:
                return None
            if f["count"] is not None:
                f["count"] -= 1
                if f["count"] <= 0:
                    del self._on[fault]
            return f

    def __contains__(self, fault: str) -> bool:
        return fault in self._on
