"""pytest plugin for the hardware tests: the twin by default, real devices with ``--hil FILE``.

Enable it in ``tests/conftest.py``::

    pytest_plugins = ["hil.cli.pytest_plugin"]

(or ``pytest -p hil.cli.pytest_plugin``). It adds:

* ``--hil FILE``: a device file whose ``[connections]`` name the real devices; without it the
  tests run against the digital twin (``mocks.twin``, seed ``--hil-seed``, default 1 as every
  ``--seed`` of the ``hil`` command);
* ``--hil-timeout S``: the timeout of the test function itself (not of its fixtures: opening the
  devices has the drivers' own timeouts) for every test marked ``needs`` (default 300 s; a test's
  own ``@pytest.mark.timeout`` wins), through pytest-timeout when it is installed and a SIGALRM
  timer otherwise;
* the marker ``@pytest.mark.needs("inclinometer", ...)``: the devices a test uses, among
  ``cameras``, ``inclinometer``, ``met``, ``turntable``; the test is skipped when one is not
  configured (a device file without that connection);
* fixtures: ``hil_session`` (session scope: devices, device file, twin or None, limits, options),
  ``hil_devices`` (the DeviceSet, skipping by ``needs``) and ``hil_check`` (run one phase of the
  ``hil check`` plan -> :class:`hil.check.framework.PhaseResult`).

A test module can also import the fixtures (``from hil.cli.pytest_plugin import hil_session,
hil_devices, hil_check``) to run without the plugin; ``--hil`` and the timeouts need the plugin.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from hil.cli.common import SEED_DEFAULT

__all__ = ["HilSession", "DEVICE_NAMES", "open_session", "hil_session", "hil_devices", "hil_check"]

#: What ``needs`` accepts ("camera" is taken as "cameras").
DEVICE_NAMES = ("cameras", "inclinometer", "met", "turntable")
DEFAULT_TIMEOUT_S = 300.0


@dataclass
class HilSession:
    """What the hardware tests run on. twin: the mocks.twin.Twin, or None for real devices."""

    devices: object
    device: object
    twin: object
    limits: object
    options: object
    device_file: str | None

    @property
    def real(self) -> bool:
        return self.twin is None

    def has(self, need: str) -> bool:
        """Is the device ``need`` (DEVICE_NAMES) configured?"""
        need = _normalise(need)
        if need == "cameras":
            return bool(self.devices.cameras)
        return getattr(self.devices, need) is not None

    def run_phase(self, name: str, **option_changes):
        """Run the phase ``name`` of the check plan; returns its PhaseResult."""
        from hil.check.phases import run_check

        opts = replace(self.options, **option_changes) if option_changes else self.options
        res = run_check(self.devices, self.device, limits=self.limits, budget=self.limits.budget, options=opts,
                        only=[name])
        return res.phase(name)


def _normalise(need: str) -> str:
    n = "cameras" if need == "camera" else need
    if n not in DEVICE_NAMES:
        raise pytest.UsageError(f"@pytest.mark.needs({need!r}): unknown device; use {', '.join(DEVICE_NAMES)}")
    return n


def open_session(device_file=None, seed: int = SEED_DEFAULT) -> HilSession:
    """Devices for the hardware tests: real ones from ``device_file``'s connections, else the twin.
    A ``device_file`` without ``[connections]`` is a usage error (nothing real to test)."""
    from hil.check.limits import load_limits
    from hil.check.phases import CheckOptions
    from hil.device import load_device
    from hil.cli.common import open_devices

    if device_file is None:
        devices, twin = open_devices(None, mock=True, seed=seed)
        device = twin.nominal
    else:
        device = load_device(device_file)
        if not device.tables.get("connections"):
            raise pytest.UsageError(_no_connections(device_file))
        devices, twin = open_devices(device, mock=False)
    return HilSession(devices, device, twin, load_limits(device), CheckOptions(),
                      None if device_file is None else str(device_file))


# ------------------------------------------------------------------------------ hooks
def pytest_addoption(parser):
    group = parser.getgroup("hil", "hardware-in-the-loop tests")
    group.addoption("--hil", action="store", default=None, metavar="FILE",
                    help="device file with [connections] of the real devices (default: the digital twin)")
    group.addoption("--hil-seed", action="store", type=int, default=SEED_DEFAULT,
                    help=f"seed of the twin (default {SEED_DEFAULT})")
    group.addoption("--hil-timeout", action="store", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                    help=f"timeout of each test marked 'needs' (default {DEFAULT_TIMEOUT_S:g} s)")


def pytest_configure(config):
    config.addinivalue_line("markers", "needs(*devices): devices the test uses (cameras, inclinometer, met, "
                                       "turntable); skipped when one is not configured; gets --hil-timeout")
    path = config.getoption("--hil", default=None)
    if path is not None:
        check_device_file(path)


def check_device_file(path) -> None:
    """One :class:`pytest.UsageError` naming the file and what is wrong when ``--hil FILE`` cannot
    be used: no such file, a device file that does not read (its field), no ``[connections]``,
    or a connection its driver refuses (unknown driver or key, no port). Runs at configure time,
    before any test, so a bad file is one message and not an error per test. The devices are
    built, not connected: a port that does not answer is the tests' finding. Drivers that a
    ``conftest.py`` registers must be registered by the rootdir's conftest (loaded before this)."""
    from hil.errors import HilError

    if not Path(path).is_file():
        raise pytest.UsageError(f"--hil {path}: no such device file")
    from drivers.connections import open_device_set
    from hil.cli.common import register_drivers
    from hil.device import load_device

    try:
        device = load_device(path)
    except HilError as exc:
        raise pytest.UsageError(f"--hil {path}: not a usable device file: {exc}") from None
    if not device.tables.get("connections"):
        raise pytest.UsageError(_no_connections(path))
    register_drivers()
    try:
        open_device_set(device)  # built, not connected (nothing to close)
    except HilError as exc:
        raise pytest.UsageError(f"--hil {path}: {exc}") from None


def _no_connections(path) -> str:
    return (f"--hil {path}: the device file has no [connections] table, so there is no real device to test; "
            "add one (docs/formats.md) or run without --hil for the digital twin")


def _timeout_of(item) -> float | None:
    if item.get_closest_marker("needs") is None:
        return None
    mark = item.get_closest_marker("timeout")
    if mark is not None:
        return None  # the test's own timeout (pytest-timeout) applies
    return float(item.config.getoption("--hil-timeout", default=DEFAULT_TIMEOUT_S))


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("timeout"):
        return
    for item in items:
        t = _timeout_of(item)
        if t is not None:
            item.add_marker(pytest.mark.timeout(t, func_only=True))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    """Without pytest-timeout: a SIGALRM timer (main thread, POSIX) for tests marked ``needs``."""
    t = None if item.config.pluginmanager.hasplugin("timeout") else _timeout_of(item)
    usable = t is not None and hasattr(signal, "SIGALRM") and threading.current_thread() is threading.main_thread()
    if not usable:
        yield
        return

    def _expired(signum, frame):
        raise TimeoutError(f"{item.nodeid}: no result after {t:g} s (--hil-timeout)")

    old = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, t)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="session")
def hil_session(request):
    """The devices of the hardware tests (the twin unless ``--hil FILE``), opened once."""
    sess = open_session(request.config.getoption("--hil", default=None),
                        int(request.config.getoption("--hil-seed", default=SEED_DEFAULT)))
    yield sess
    sess.devices.close()


def _skip_missing(request, sess: HilSession) -> None:
    for mark in request.node.iter_markers("needs"):
        missing = [d for d in mark.args if not sess.has(d)]
        if missing:
            where = sess.device_file or "the twin"
            pytest.skip(f"needs {', '.join(missing)}: not configured in {where}")


@pytest.fixture
def hil_devices(request, hil_session):
    """The DeviceSet; the test is skipped if a device of its ``needs`` marker is missing."""
    _skip_missing(request, hil_session)
    return hil_session.devices


@pytest.fixture
def hil_check(request, hil_session):
    """``hil_check(phase, **option_changes)`` runs one phase of the check plan on the session's
    devices and returns its PhaseResult (the test is skipped as for ``hil_devices``)."""
    _skip_missing(request, hil_session)
    return hil_session.run_phase
