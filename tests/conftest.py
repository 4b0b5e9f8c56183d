"""Shared test set-up: tests/ on the path, a quiet ERFA, the hardware tests'
plugin, the calibration night shared by the field tests, and the groups that keep shared fixtures on
one worker of a parallel run.

The tests live in tests/core, drivers, mocks, calibration, field and cli (as the packages); the
helpers they share (skyref, reference_frames, shared_data, field_records, stub_devices, data/)
stay in tests/, which this file puts on sys.path. Test file names are unique across the folders (pytest's
default import mode needs that without __init__.py files)."""

import inspect
import os
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("MPLBACKEND", "Agg")
warnings.filterwarnings("ignore", message=".*finals2000A.all has expired.*")

pytest_plugins = ["hil.cli.pytest_plugin"]


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def field_calibration(tmp_path_factory):
    """The calibration night of the field twin's head, seed 1 (field.calibration_night), with
    the default plan (80 samples) and no cross-validation: shared by the field tests."""
    from field.calibration_night import calibrate_field_head

    return calibrate_field_head(tmp_path_factory.mktemp("calibration-night"), seed=1, crossval=False)


TESTS = Path(__file__).resolve().parent


def _shared_fixture_group(item) -> str | None:
    """The xdist group of a test: the name of the session-scoped fixture of this folder it uses
    (e.g. ``field_calibration``), else its file when it uses a module-scoped one of this folder,
    else None (the test may run on any worker)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return None
    module_scoped = False
    for name in info.names_closure:
        for fd in info.name2fixturedefs.get(name, ()):
            try:
                ours = Path(inspect.getsourcefile(fd.func)).resolve().is_relative_to(TESTS)
            except TypeError:  # a fixture without a source file (built in)
                ours = False
            if ours and fd.scope in ("session", "package"):
                return name
            module_scoped |= ours and fd.scope in ("module", "class")
    return item.nodeid.split("::")[0] if module_scoped else None


def pytest_collection_modifyitems(config, items):
    """For ``make test`` (pytest-xdist, ``-n auto --dist loadgroup``): a test that uses a
    fixture shared by several tests (session or module scope, defined in this folder) is grouped
    with the others that use it, so that the fixture is built once, on one worker (the
    calibration night alone takes ~20 s); every other test goes to whichever worker is free.
    xdist hands out the largest groups first. Without xdist the marks do nothing."""
    for item in items:
        group = _shared_fixture_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
