"""README examples run as printed: every line of the README's command block (section "The
command line") is run, in that order, and must exit 0 and write what it promises. The block runs
as a few chains (:data:`CHAINS`), each in an empty folder of its own and a test of its own, so that
a parallel run spreads them over its workers: a chain holds the lines that need what the lines
before them wrote.

The rule for the size (the README states it under the block): ``hil field calibrate`` gets
``--positions 4 --frames 5``, so does ``hil calibrate plan``, ``hil field run`` gets
``--samples 8``, ``hil capture`` ``--samples 4`` (replacing the printed count) and ``hil
montecarlo paper`` ``--trials 200 --no-diagnosis --no-alternatives``; nothing else is changed.
Lines that are not run: ``python -m mocks.bench`` (the emulators serve until stopped; their
own tests are tests/mocks). The tests fail when the block gains a line they do not know (in no
chain), so that every new example is run too.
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


#: The block's lines in chains that run apart, each in its own folder, in the README's order: a
#: line is in the chains whose heads its words start with. Each line needs only what the lines
#: before it in its chain wrote. ``hil solve night-01 s1`` needs the field session and the
#: capture, so the capture line runs in the field chain too (4 samples, :data:`REPEATED`).
CHAINS = {
    "field": [("field", "calibrate"), ("field", "run"), ("field", "report"), ("field", "replay"), ("capture",),
              ("solve", "night-01")],
    "capture": [("capture",), ("solve", "s1"), ("platesolve",)],
    "calibrate": [("calibrate", "plan"), ("calibrate", "capture"), ("calibrate", "solve"), ("calibrate", "report")],
    "devices": [("--help",), ("check",), ("devices", "list")],
    "montecarlo": [("montecarlo", "paper")],
}
#: Lines run in more than one chain (by their heads), each the prerequisite of a later line there.
REPEATED = {("capture",)}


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


def _starts(words: list[str], head: tuple) -> bool:
    return tuple(words[1:1 + len(head)]) == head


def chain_lines(name: str) -> list[str]:
    """The README lines of chain ``name``, in the README's order."""
    return [line for line in readme_commands() if any(_starts(shlex.split(line), h) for h in CHAINS[name])]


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
    not_run = [line for line in lines if any(tuple(shlex.split(line)[:len(h)]) == h for h in NOT_RUN)]
    assert not_run == ["python -m mocks.bench examples/head-uvc-ags-wxt536-esp301.toml"]
    # every other line is in a chain, and in one only but for the listed prerequisites
    for line in lines:
        if line in not_run:
            continue
        words = shlex.split(line)
        chains = [name for name, heads in CHAINS.items() if any(_starts(words, h) for h in heads)]
        repeated = any(_starts(words, h) for h in REPEATED)
        assert chains and (len(chains) == 1 or repeated), f"{line}: in the chains {chains}"


@pytest.mark.slow
@pytest.mark.timeout(1800)  # the field chain: a calibration, a session, a replay; minutes on a busy 2-core machine
@pytest.mark.parametrize("chain", sorted(CHAINS))
def test_every_readme_command_runs_as_printed(tmp_path, chain):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    lines = chain_lines(chain)
    assert lines, f"no README line in the chain {chain}"
    for line in lines:
        words = small(shlex.split(line))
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
    if chain == "field":
        assert json.loads((tmp_path / "night-01" / "summary.json").read_text())["fixes_solved"] == 8
