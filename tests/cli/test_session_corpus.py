"""A corpus of broken session folders, each made from one good field session, read by
`hil solve`, `hil field report` and `hil field replay` as a user runs them: never a
traceback; bad input named by file, line and field; a line that cannot be used does not stop
the others; paths never followed out of the folder; only regular files opened; a sample solved
without one of its cameras visible in the table; exit codes as documented (hil.errors)."""

import json
import os
import shutil
import threading

import pytest
from typer.testing import CliRunner

import hil.session as hs
from field.runner import RunConfig
from field.twin import run_twin_session
from hil.cli import app
from hil.errors import EXIT_BAD_INPUT, EXIT_NOTHING_SOLVED, EXIT_OK

N = 4


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A field session of 4 samples (single position), solved and summarised."""
    out = tmp_path_factory.mktemp("corpus") / "good"
    res = run_twin_session(out, seed=5, config=RunConfig(samples=N, plan="single", frame_every=0, frames="full", figures=False))
    assert res.solved == N
    return out


def _lines(folder):
    return [json.loads(t) for t in (folder / "samples.jsonl").read_text().splitlines()]


def _write_lines(folder, lines):
    (folder / "samples.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))


def _edit_line(k, fn):
    def edit(folder):
        lines = _lines(folder)
        fn(lines[k])
        _write_lines(folder, lines)
    return edit


def _edit_meta(fn):
    def edit(folder):
        meta = json.loads((folder / "session.json").read_text())
        fn(meta)
        (folder / "session.json").write_text(json.dumps(meta))
    return edit


def _raw(fn):
    def edit(folder):
        p = folder / "samples.jsonl"
        p.write_bytes(fn(p.read_bytes()))
    return edit


def _set(path, value):
    def fn(obj):
        *head, last = path.split(".")
        for key in head:
            obj = obj[key]
        if value is KeyError:
            del obj[last]
        else:
            obj[last] = value
    return fn


def _shift_utc(line, seconds):
    from datetime import datetime, timedelta

    t = datetime.fromisoformat(line["utc"][:-1]) + timedelta(seconds=seconds)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%f") + "Z"


def _symlink_frame(target):
    def edit(folder):
        p = folder / "frames" / "000001_cam0.png"
        p.unlink()
        os.symlink(target(folder), p)
    return edit


def _fifo_frame(folder):
    p = folder / "frames" / "000001_cam0.png"
    p.unlink()
    os.mkfifo(p)


def _huge_png(folder):
    import struct
    import zlib

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    head = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)  # 10^10 pixels said, a few bytes given
    (folder / "frames" / "000001_cam0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", head)
                                                         + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def _other_session_frame(folder):
    other = folder.parent / (folder.name + "-other")
    shutil.copytree(folder, other)
    _edit_line(1, _set("frames.cam0", f"../{other.name}/frames/000000_cam0.png"))(folder)


# case: (how the good session is broken, exit code of hil solve, words its output must have, solved samples)
CASES = {
    "non-UTF-8 byte in a line": (_raw(lambda b: b.replace(b'"sample":2', b'"sample":2,"x":"\xff"', 1)), EXIT_OK,
                                 ["samples.jsonl:3", "not UTF-8"], N - 1),
    "frame path not a string": (_edit_line(1, _set("frames.cam0", 5)), EXIT_OK,
                                ["samples.jsonl:2", "frames.cam0", "warning"], N),
    "absolute frame path": (_edit_line(1, _set("frames.cam0", "/etc/passwd")), EXIT_OK,
                            ["samples.jsonl:2", "frames.cam0", "absolute path", "warning"], N),
    "another session's frame": (_other_session_frame, EXIT_OK, ["frames.cam0", "leaves the session folder"], N),
    "symbolic link out of the folder": (_symlink_frame(lambda f: "/dev/zero"), EXIT_OK,
                                        ["symbolic link", "outside the session folder"], N),
    "FIFO as a frame": (_fifo_frame, EXIT_OK, ["FIFO", "not a regular file"], N),
    "PNG claiming 10^10 pixels": (_huge_png, EXIT_OK, ["100000 x 100000", "not decoded"], N),
    "missing camera frame file": (lambda f: (f / "frames" / "000002_cam1.png").unlink(), EXIT_OK,
                                  ["frame file is missing", "warning", "solved with 2 of 3 cameras"], N),
    "duplicate sample number": (_edit_line(2, _set("sample", 1)), EXIT_OK,
                                ["samples.jsonl:3", "sample number 1 again", "first on line 2"], N - 1),
    "pressure as a string": (_edit_line(0, _set("met.pressure_hpa", "990")), EXIT_OK,
                             ["samples.jsonl:1", "met.pressure_hpa", "'990'"], N - 1),
    "utc an hour off its frames": (_edit_line(3, lambda x: x.update(utc=_shift_utc(x, 3600))), EXIT_OK,
                                   ["frame_utc.cam0", "-3600.000 s", "not used"], N - 1),
    "one camera stamped a second off": (_edit_line(3, lambda x: x["frame_utc"].update(cam2=_shift_utc(x, 1.0))),
                                        EXIT_OK, ["frame_utc.cam2", "+1.000 s", "solved with 2 of 3 cameras"], N),
    "utc not a time": (_edit_line(0, _set("utc", "2014-13-45T99:00:00Z")), EXIT_OK, ["samples.jsonl:1", "'utc'"], N - 1),
    "line longer than the bound": (_edit_line(0, _set("pad", "x" * (hs.MAX_LINE_BYTES + 10))), EXIT_OK,
                                   ["samples.jsonl:1", "longer than"], N - 1),
    "tilt not numbers": (_edit_line(0, _set("tilt_deg", ["a", 1])), EXIT_OK, ["tilt_deg"], N - 1),
    "errors not a list": (_edit_line(0, _set("errors", 7)), EXIT_OK, ["field 'errors'"], N),
    "all lines broken": (_raw(lambda b: b.replace(b"{", b"[")), EXIT_NOTHING_SOLVED, ["not valid JSON"], 0),
    "site without lat_deg": (_edit_meta(_set("site.lat_deg", KeyError)), EXIT_BAD_INPUT,
                             ["session.json", "site.lat_deg"], None),
    "dov_arcsec as strings": (_edit_meta(_set("site.dov_arcsec", ["1", "2"])), EXIT_BAD_INPUT,
                              ["session.json", "site.dov_arcsec"], None),
    "reference kind unknown": (_edit_meta(_set("reference.kind", "magnetic")), EXIT_BAD_INPUT,
                               ["reference.kind"], None),
    "device path outside the folder": (_edit_meta(_set("device", "../good/device.toml")), EXIT_BAD_INPUT,
                                       ["session.json", "'device'", "leaves the session folder"], None),
    "device path absolute": (_edit_meta(_set("device", "/etc/hostname")), EXIT_BAD_INPUT,
                             ["'device'", "absolute path"], None),
    "binary device file": (lambda f: (f / "device.toml").write_bytes(b"\x00\xffELF\x02\x01"), EXIT_BAD_INPUT,
                           ["device.toml", "not a TOML text file"], None),
    "device file a FIFO": (lambda f: ((f / "device.toml").unlink(), os.mkfifo(f / "device.toml")), EXIT_BAD_INPUT,
                           ["device file is a FIFO"], None),
    "session.json not UTF-8": (lambda f: (f / "session.json").write_bytes(b'{"device": "\xfe"}'), EXIT_BAD_INPUT,
                               ["session.json", "not UTF-8"], None),
    "session.json a list": (lambda f: (f / "session.json").write_text("[1, 2]"), EXIT_BAD_INPUT,
                            ["session.json", "JSON object"], None),
    "samples.jsonl a FIFO": (lambda f: ((f / "samples.jsonl").unlink(), os.mkfifo(f / "samples.jsonl")),
                             EXIT_BAD_INPUT, ["samples.jsonl", "not a regular file"], None),
}


def _copy(good, tmp_path, name):
    dst = tmp_path / "good"
    shutil.copytree(good, dst, symlinks=True)
    return dst


def _invoke(args, timeout_s=240):
    """CliRunner in a thread with a bound: a read that blocks (a FIFO) must not hang the test."""
    out = {}
    t = threading.Thread(target=lambda: out.update(r=CliRunner().invoke(app, args)), daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive(), f"hil {' '.join(args)} hung"
    return out["r"]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", sorted(CASES))
def test_hil_solve_on_a_broken_session(good, tmp_path, case):
    breaker, code, words, solved = CASES[case]
    folder = _copy(good, tmp_path, case)
    breaker(folder)
    r = _invoke(["solve", str(folder)])
    text = r.output
    assert "Traceback" not in text and (r.exception is None or isinstance(r.exception, SystemExit)), text
    assert r.exit_code == code, text
    for w in words:
        assert w in text, (w, text)
    if solved is not None:
        assert f"{solved} of " in text
        js = _invoke(["solve", str(folder), "--json"])  # the same, as records a script reads
        recs = [json.loads(t) for t in js.stdout.splitlines() if t.startswith("{")]
        assert sum(r["ok"] for r in recs) == solved and js.exit_code == code


def _fixes(folder, fn):
    p = folder / "fixes.jsonl"
    recs = [json.loads(t) for t in p.read_text().splitlines()]
    p.write_text(fn(recs))


FIX_CASES = {
    "a renamed key": (lambda recs: "".join(json.dumps({("astro" if k == "astronomic" else k): v for k, v in r.items()})
                                           + "\n" if r["sample"] == 1 else json.dumps(r) + "\n" for r in recs),
                      ["fixes.jsonl:2", "'astronomic'", "cannot be read"], N - 1),
    "a non-UTF-8 line": (lambda recs: "".join(json.dumps(r) + "\n" for r in recs[:2]) + "\udcff\n"
                         + "".join(json.dumps(r) + "\n" for r in recs[2:]), ["fixes.jsonl:3", "not UTF-8"], N),
    "fixes whose lines never reached disk (a kill -9)": (
        lambda recs: "".join(json.dumps(r) + "\n" for r in recs) + "".join(
            json.dumps(dict(recs[-1], sample=N + k)) + "\n" for k in range(3)),
        ["whose line never reached disk", str(N), str(N + 2)], N),
    "the same sample twice": (lambda recs: "".join(json.dumps(r) + "\n" for r in recs + recs[:1]),
                              ["repeated", "samples 0"], N),
}


@pytest.mark.parametrize("case", sorted(FIX_CASES))
def test_field_report_on_broken_fix_records(good, tmp_path, case):
    fn, words, scored = FIX_CASES[case]
    folder = _copy(good, tmp_path, case)
    text = fn([json.loads(t) for t in (folder / "fixes.jsonl").read_text().splitlines()])
    (folder / "fixes.jsonl").write_bytes(text.encode("utf-8", "surrogateescape"))
    r = _invoke(["field", "report", str(folder)])
    assert "Traceback" not in r.output and r.exit_code == 0, r.output
    for w in words:
        assert w in r.output, (w, r.output)
    s = json.loads((folder / "summary.json").read_text())
    # only fixes of recorded samples are counted: never "recorded 4, solved 7"
    assert s["fix_records"] == scored and s["fixes_solved"] <= s["samples_recorded"] == N


def test_replay_on_a_broken_session_says_why_and_exits_by_what_it_solved(good, tmp_path):
    folder = _copy(good, tmp_path, "replay")
    _edit_line(2, _set("frames.cam0", "../../x.png"))(folder)
    _raw(lambda b: b.replace(b"{", b"[", 1))(folder)  # the first line: not JSON
    r = _invoke(["field", "replay", str(folder)])
    assert r.exit_code == EXIT_OK and "Traceback" not in r.output, r.output
    recs = [json.loads(t) for t in (folder / "replay" / "fixes.jsonl").read_text().splitlines()]
    assert [x["ok"] for x in recs] == [False, True, True, True]
    assert "not valid JSON" in recs[0]["reason"] and any("leaves the session folder" in w for w in recs[2]["warnings"])
    _raw(lambda b: b.replace(b"{", b"["))(folder)
    r = _invoke(["field", "replay", str(folder)])  # the first replay's result is not replaced silently
    assert r.exit_code == EXIT_BAD_INPUT and "--overwrite" in r.output, r.output
    r = _invoke(["field", "replay", str(folder), "--overwrite"])
    assert r.exit_code == EXIT_NOTHING_SOLVED and "no sample was solved" in r.output
