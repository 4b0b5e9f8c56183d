"""``pytest --hil FILE`` with an unusable device file is one usage error (exit code 4) naming the
file and what is wrong, before any test runs: not an error per test with a traceback each."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from hil.device import nominal_device, save_device

_TESTS = """
    import pytest

    @pytest.mark.needs("cameras")
    def test_a(hil_devices):
        pass

    @pytest.mark.needs("inclinometer")
    def test_b(hil_devices):
        pass
"""


def _run(tmp_path, head):
    (tmp_path / "test_rig.py").write_text(textwrap.dedent(_TESTS))
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "hil.cli.pytest_plugin", "-p", "no:cacheprovider",
                           "--hil", str(head), "-q", "test_rig.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("case, needle", [
    ("no-connections", "has no [connections] table"),
    ("bad-field", "camera[0].focal_length_mm"),
    ("unknown-driver", "unknown driver 'no-such-driver'"),
    ("missing", "no such device file"),
])
def test_an_unusable_device_file_is_one_usage_error(tmp_path, case, needle):
    head = save_device(nominal_device(), tmp_path / "dev.toml")
    if case == "bad-field":
        head.write_text(head.read_text().replace("focal_length_mm = ", "focal_length_mm = -", 1))
    elif case == "unknown-driver":
        head.write_text(head.read_text() + '\n[connections.inclinometer]\ndriver = "no-such-driver"\nport = "x"\n')
    elif case == "missing":
        head = tmp_path / "nothing.toml"
    proc = _run(tmp_path, head)
    text = proc.stdout + proc.stderr
    assert proc.returncode == pytest.ExitCode.USAGE_ERROR, text
    assert needle in proc.stderr and str(head) in proc.stderr, text
    assert "Traceback" not in text and "passed" not in text and "error" not in proc.stdout.lower()
    assert len(text.strip().splitlines()) <= 3, text
