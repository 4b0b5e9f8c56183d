"""Checks shared by the field tests: the four records of a session folder (samples.jsonl, the
frames, fixes.jsonl, the Rerun recording) against each other and against summary.json, and a
`hil field run` in a real subprocess.

After a stop that let the session end (Ctrl-C, SIGTERM, a full disk, a failed write) the four
records hold exactly the same samples and the summary counts them. After a kill -9 each
record is a prefix of the one before it (the writer's order: frames, line, fix, recording):
the frames may hold the one sample whose line was being written, fixes.jsonl may lack the last
line's record, and the recording lags by at most what rerun had not flushed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from field.recording import SCALARS, read_recording, recording_files, scalar_values
from field.summary import read_fixes
from hil.score import Scorer
from hil.session import Session

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from hil.cli.field_app import field_app; field_app(sys.argv[1:], prog_name='hil field')"


def folder_values(folder) -> dict[str, dict[int, float]]:
    """The scalar entities of field.recording, recomputed from the session folder's own files:
    samples.jsonl, fixes.jsonl and session.json (errors as the summary scores them: against the
    twin's truth on a twin session, else the surveyed reference)."""
    session = Session(folder)
    scorer = Scorer.for_session(session)
    lines = {json.loads(t)["sample"]: json.loads(t) for t in (Path(folder) / "samples.jsonl").read_text().splitlines()}
    out: dict[str, dict[int, float]] = {e: {} for e in SCALARS}
    for rec in read_fixes(Path(folder) / "fixes.jsonl"):
        if rec["sample"] not in lines:  # cannot happen with the writer's order; checked in check_records
            continue
        line = lines[rec["sample"]]
        row = {}
        if rec["ok"]:
            row = scorer.one(rec["geodetic"], line)
        for ent, v in scalar_values(line, rec, row).items():
            out[ent][rec["sample"]] = v
    return out


def assert_recording_matches(folder, rec: dict, partial: bool = False) -> None:
    """Every scalar of the recording equals the value recomputed from the folder's files, and
    (unless ``partial``: a recording cut short, each entity up to its own last chunk) every
    value of the files is in the recording."""
    want = folder_values(folder)
    for ent in SCALARS:
        got = dict(zip(rec[ent]["sample"].tolist(), rec[ent]["values"])) if ent in rec else {}
        if partial:
            assert got == {k: want[ent][k] for k in got if k in want[ent]} and set(got) <= set(want[ent]), ent
        else:
            assert got == want[ent], ent  # float64 both ways: equal, not close


def recorded_samples(rec: dict) -> set[int]:
    """The samples any entity of a recording holds."""
    out: set[int] = set()
    for ent in rec.values():
        out.update(int(k) for k in ent["sample"])
    return out


def frame_files(folder) -> dict[int, set[str]]:
    """Frame files in FOLDER/frames by sample number (names ``NNNNNN_cam.png``)."""
    out: dict[int, set[str]] = {}
    for p in (Path(folder) / "frames").glob("*.png"):
        m = re.fullmatch(r"(\d{6})_(.+)\.png", p.name)
        assert m, f"a stray file in frames/: {p.name}"  # no temporary file left behind
        out.setdefault(int(m.group(1)), set()).add(f"frames/{p.name}")
    return out


def check_records(folder, *, killed: bool = False, recording_lag: int = 0) -> dict:
    """Check the four records of ``folder`` against each other (see the module docstring) and
    return what they hold: {"lines", "fixes", "solved", "recording"} (sample numbers / counts).
    ``killed``: the process was killed (prefix relations); ``recording_lag``: samples the
    recording may lack at its end after a kill."""
    folder = Path(folder)
    text = (folder / "samples.jsonl").read_text() if (folder / "samples.jsonl").exists() else ""
    assert text == "" or text.endswith("\n"), "a half line in samples.jsonl"
    lines = [json.loads(t) for t in text.splitlines()]
    first = lines[0]["sample"] if lines else 0
    numbers = [x["sample"] for x in lines]
    assert numbers == list(range(first, first + len(lines))), "samples.jsonl: numbers not consecutive"
    named: dict[int, set[str]] = {}
    for x in lines:
        paths = {p for p in x["frames"].values() if p is not None}
        assert all((folder / p).is_file() for p in paths), f"sample {x['sample']}: a frame of its line is missing"
        named[x["sample"]] = paths
    on_disk = frame_files(folder)
    extra = {k: v for k, v in on_disk.items() if named.get(k) != v}
    if killed:  # at most the sample whose line was being written when the process died
        assert set(extra) <= {first + len(lines)}, f"frames without a line: {sorted(extra)}"
    else:
        assert not extra, f"frames and lines disagree for samples {sorted(extra)}"
    fixes_text = (folder / "fixes.jsonl").read_text() if (folder / "fixes.jsonl").exists() else ""
    fixes = [json.loads(t) for t in fixes_text.splitlines() if t.strip()]
    fix_numbers = [f["sample"] for f in fixes]
    if killed:
        assert fix_numbers == numbers[:len(fix_numbers)] and len(fix_numbers) >= len(numbers) - 1, \
            "fixes.jsonl is not the lines' prefix (at most the last line's fix may be missing)"
    else:
        assert fix_numbers == numbers, "fixes.jsonl and samples.jsonl disagree"
    held: set[int] = set()
    if recording_files(folder):
        rec = read_recording(folder)
        held = recorded_samples(rec)
        if killed:
            assert held <= set(fix_numbers), "the recording holds a sample without a fix record"
            assert len(held) >= len(fix_numbers) - recording_lag, (len(held), len(fix_numbers))
        else:
            assert held == set(numbers), f"the recording holds {sorted(held ^ set(numbers))} differently"
        assert_recording_matches(folder, rec, partial=killed)
    return {"lines": numbers, "fixes": fix_numbers, "solved": sum(bool(f["ok"]) for f in fixes), "recording": held}


def check_summary(folder, held: dict) -> dict:
    """summary.json says what the records hold (``held`` from :func:`check_records`)."""
    s = json.loads((Path(folder) / "summary.json").read_text())
    n = len(held["lines"])
    assert s["samples_recorded"] == n and s["fix_records"] == len(held["fixes"]) == n
    assert s["fixes_solved"] == held["solved"]
    assert s["lateness"]["n"] == n  # the lateness of every recorded line, none more or fewer
    book = s["records"]
    assert book["lines"] == n and not book["fix_records_without_line"] and not book["lines_without_fix_record"]
    assert not book["frames_missing"] and not book["frames_not_in_any_line"]
    if "recording" in book and book["recording"].get("files"):
        assert book["recording"]["samples"] == n and not book["recording"]["samples_missing"]
    run = s.get("run") or {}
    if run:
        # this run's own account agrees with the files (a fresh session: the run took them all)
        if run.get("first_sample", 0) == 0:
            assert run["recorded"] == n and run["lateness"]["n"] == n and run["fix_records"] == n
        assert run["taken"] == run["recorded"] + sum(run["not_recorded"].values())
    return s


def start_cli(args: list[str], **kw) -> subprocess.Popen:
    """``hil field ARGS`` in a subprocess (its own stdout/stderr pipes)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    return subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **kw)


def start_realtime(out: Path, samples: int, *extra: str, figures: bool = False) -> subprocess.Popen:
    """A real-time twin session at 5 Hz in a subprocess (it is stopped in mid-run, whatever the
    machine's speed); ``figures``: the summary's figures drawn at its end (``--no-figures``
    unless asked: only the numbers are checked)."""
    return start_cli(["run", "--out", str(out), "--samples", str(samples), "--plan", "single", "--no-live",
                      "--clock", "realtime", "--rate", "5", *([] if figures else ["--no-figures"]), *extra])


def wait_lines(path: Path, n: int, proc, timeout: float = 120.0) -> None:
    """Wait until ``path`` has ``n`` lines (AssertionError if the run ends or stalls first)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("the run did not reach its samples in time")
