"""README examples run as printed: every line of the README's command block (section "The
command line") is run, in that order, in one empty folder, and must exit 0 and write what it
promises.

The rule for the size (the README states it under the block): ``hil field calibrate`` gets
``--positions 4 --frames 5``, so does ``hil calibrate plan``, ``hil field run`` gets
``--samples 8``, ``hil capture`` ``--samples 4`` (replacing the printed count) and ``hil
montecarlo paper`` ``--trials 200 --no-diagnosis --no-alternatives``; nothing else is changed.
Lines that are not run: ``python -m mocks.bench`` (the emulators serve until stopped; their
own tests are tests/mocks). The test fails when the block gains a line it does not know, so
that every new example is run too.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HIL = Path(sys.executable).with_name("hil")

#: (command words) -> options put in place of the printed ones (the small size).
SMALL = {("field", "calibrate"): {"--positions": "4", "--frames": "5"}, ("calibrate", "plan"): {"--positions": "4", "--frames": "5"},
         ("field", "run"): {"--samples": "8"}, ("capture",): {"--samples": "4"},
         ("montecarlo", "paper"): {"--trials": "200", "--no-diagnosis": None, "--no-alternatives": None}}
#: Lines not run, by their first words, and why.
NOT_RUN = {("python", "-m", "mocks.bench"): "serves the emulators until stopped"}
#: What each command promises to leave behind (files relative to the folder), or the JSON it prints.
PROMISED = {
    ("field", "calibrate"): ["cal/calibrated.toml", "cal/report/report.md"],
    ("field", "run"): ["night-01/summary.json", "night-01/session.rrd", "night-01/device.toml",
                       "night-01/fig9_position_error.png", "night-01/fig10_azimuth_error.png"],
    ("field", "report"): ["night-01/summary.txt"],
    ("field", "replay"): ["night-01/replay/fixes.jsonl", "night-01/replay/summary.json", "night-01/replay/device.toml"],
    ("capture",): ["s1/samples.jsonl", "s1/session.json", "s1/frames/000000_cam1.png"],
    ("calibrate", "plan"): ["plan.toml"],
    ("calibrate", "capture"): ["cal-night/samples.jsonl"],
    ("calibrate", "solve"): ["head.toml", "head.fit.json"],
    ("calibrate", "report"): ["cal-report/report.md"],
    ("check",): ["check.json"],
    ("montecarlo", "paper"): ["mc"],
}


def readme_commands() -> list[str]:
    """The lines of the README's command block, without their comments."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## The command line\s+```\n(.*?)```", text, re.S).group(1)
    return [re.split(r"\s+#\s", line, maxsplit=1)[0].strip() for line in block.splitlines() if line.strip()]


def small(words: list[str]) -> list[str]:
    """``words`` with :data:`SMALL`'s options in place of the printed ones."""
    for head, opts in SMALL.items():
        if tuple(words[1:1 + len(head)]) == head:
            words = list(words)
            for opt, value in opts.items():
                if opt in words:
                    i = words.index(opt)
                    del words[i:i + (2 if value is not None else 1)]
                words += [opt] + ([value] if value is not None else [])
    return words


def _key(words: list[str]):
    for table in (PROMISED, SMALL):
        for head in sorted(table, key=len, reverse=True):
            if tuple(words[1:1 + len(head)]) == head:
                return head
    return None


def test_the_readme_block_is_parsed():
    lines = readme_commands()
    assert lines[0] == "hil --help" and len(lines) >= 15
    for line in lines:
        words = shlex.split(line)
        assert words[0] in ("hil", "python"), line
        assert not any(c in line for c in "[]|<>") and "FILE" not in line, f"not a runnable line: {line}"
    assert small(shlex.split("hil field run --mock --samples 1000 --out x")) == \
        ["hil", "field", "run", "--mock", "--out", "x", "--samples", "8"]


@pytest.mark.slow
@pytest.mark.timeout(2400)  # some 15 commands, two calibrations among them: minutes on a busy 2-core machine
def test_every_readme_command_runs_as_printed(tmp_path):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    ran = []
    for line in readme_commands():
        words = shlex.split(line)
        skip = next((why for head, why in NOT_RUN.items() if tuple(words[:len(head)]) == head), None)
        if skip:
            ran.append(("not run", line))
            continue
        words = small(words)
        cmd = [str(HIL)] + words[1:]
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
        print(f"{time.monotonic() - t0:7.1f} s  {' '.join(words)}")  # shown with -s: where the time goes
        assert r.returncode == 0, f"{line}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        key = _key(words)
        for rel in PROMISED.get(key, []):
            assert (tmp_path / rel).exists(), f"{line}: {rel} not written"
        if words[1] in ("platesolve",):
            assert json.loads(r.stdout)["ok"] is True
        if words[1] == "solve":  # one fix record a recorded sample, of every session named
            fixes = [json.loads(t) for t in r.stdout.splitlines()]
            folders = [w for w in words[2:] if (tmp_path / w / "samples.jsonl").is_file()]
            recorded = sum(len((tmp_path / w / "samples.jsonl").read_text().splitlines()) for w in folders)
            assert folders and len(fixes) == recorded and all(f["ok"] for f in fixes)
        ran.append(("ran", line))
    assert [line for how, line in ran if how == "not run"] == ["python -m mocks.bench examples/head-uvc-ags-wxt536-esp301.toml"]
    assert json.loads((tmp_path / "night-01" / "summary.json").read_text())["fixes_solved"] == 8
