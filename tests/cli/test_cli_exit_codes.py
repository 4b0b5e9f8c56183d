"""Exit codes as documented (hil/errors.py): a file that could not be written is a fault of the
run (3), not bad input (2), in every command that reports errors through hil.cli.common.fail."""

from __future__ import annotations

import errno

import pytest
from typer.testing import CliRunner

import hil.session
from hil.cli import app
from hil.errors import EXIT_BAD_INPUT, EXIT_STOPPED


@pytest.fixture
def full_disk(monkeypatch):
    """Every frame's rename fails as on a full disk (ENOSPC), the way hil.session writes frames."""
    real = hil.session.os.replace

    def replace(src, dst, *a, **k):
        if str(dst).endswith(".png"):
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(hil.session.os, "replace", replace)


def test_capture_on_a_full_disk_exits_3_naming_the_file(tmp_path, full_disk):
    res = CliRunner().invoke(app, ["capture", "--mock", "--samples", "2", "--out", str(tmp_path / "s")])
    assert res.exit_code == EXIT_STOPPED, res.output
    assert "could not write the frame" in res.output and "000000_cam" in res.output


def test_bad_input_still_exits_2(tmp_path):
    res = CliRunner().invoke(app, ["solve", str(tmp_path / "no-such-session")])
    assert res.exit_code == EXIT_BAD_INPUT, res.output
