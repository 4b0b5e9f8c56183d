"""A field session on a disk that fails: a frame write refused with any errno (the run used to
hang for good), ENOSPC at every place the suite writes, a real tmpfs out of space or out of
inodes at random moments, and a file-size limit that cuts the Rerun recording.

Every run must end (the tests' timeouts are hang guards), say what failed and where, leave
the records agreeing with each other (tests/field_records.py), no temporary or half-written
file behind, and exit with the code for it (hil.errors: 3, or 1 when nothing was solved).

Faults are injected at the operating system's level where Python reaches it (``os.write``,
``os.fsync``, ``open`` in hil.session, matplotlib's ``savefig``), so the suite's own handling
of the error runs; the Rerun recording is written by rerun's own thread, so it is cut with a
real limit (RLIMIT_FSIZE) and a real full tmpfs (in a private mount namespace, when the
machine allows one: ``unshare -rm``).
"""

import errno
import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import field.runner as runner
import hil.session as hs
from field.runner import RunConfig
from field.twin import run_twin_session
from field_records import ROOT, check_records, check_summary
from hil.cli.field_app import field_app
from hil.errors import EXIT_NOTHING_SOLVED, EXIT_STOPPED

ERRNOS = {"ENOSPC": errno.ENOSPC, "EIO": errno.EIO, "EROFS": errno.EROFS, "EDQUOT": errno.EDQUOT,
          "EFBIG": errno.EFBIG}


def _fd_name(fd: int) -> str:
    try:
        return os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    except OSError:
        return ""


class FaultyDisk:
    """Refuse writes to the files whose name ``match(name)`` accepts, from the ``skip + 1``-th
    such write on, with ``code`` (ENOSPC by default): through os.write and os.fsync (the suite's
    line files), open() in hil.session (frames, JSON files, the device file) and matplotlib's
    savefig (the figures). A write that fails may have written part of its bytes first, as a
    real one does."""

    def __init__(self, monkeypatch, match, code=errno.ENOSPC, skip=0):
        self.match, self.code, self.left = match, code, skip
        self.hits: list[str] = []
        real_write, real_fsync, real_open = os.write, os.fsync, open

        def refuse(name: str) -> bool:
            if not self.match(name):
                return False
            if self.left > 0:
                self.left -= 1
                return False
            self.hits.append(name)
            return True

        def write(fd, data):
            if refuse(_fd_name(fd)):
                real_write(fd, bytes(data[:max(len(data) // 2, 1)]))  # a part of it reached the file
                raise OSError(self.code, os.strerror(self.code))
            return real_write(fd, data)

        def fsync(fd):
            if self.match(_fd_name(fd)) and self.hits:
                raise OSError(self.code, os.strerror(self.code))
            return real_fsync(fd)

        class Refusing:
            def __init__(self, f, name):
                self.f, self.name = f, name

            def write(self, data):
                if refuse(self.name):
                    self.f.write(data[:len(data) // 2])
                    raise OSError(self_code(), os.strerror(self_code()))
                return self.f.write(data)

            def __getattr__(self, attr):
                return getattr(self.f, attr)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()
                return False

        def self_code():
            return self.code

        def fake_open(path, mode="r", *args, **kwargs):
            f = real_open(path, mode, *args, **kwargs)
            return Refusing(f, os.path.basename(str(path))) if "w" in mode or "a" in mode else f

        import matplotlib.figure

        real_savefig = matplotlib.figure.Figure.savefig

        def savefig(fig, fname, *args, **kwargs):
            if refuse(os.path.basename(str(fname))):
                Path(fname).write_bytes(b"\x89PNG\r\n\x1a\n")  # a few bytes, then the disk is full
                raise OSError(self.code, os.strerror(self.code))
            return real_savefig(fig, fname, *args, **kwargs)

        monkeypatch.setattr(os, "write", write)
        monkeypatch.setattr(os, "fsync", fsync)
        monkeypatch.setattr(hs, "open", fake_open, raising=False)
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)


#: Samples of :func:`_run`: the faults land at the fourth and sixth samples or at the end.
RUN_SAMPLES = 8


def _run(out, *args, figures=False):
    """``hil field run`` in-process (the command's own handlers, exit code and messages); the
    summary's figures only with ``figures`` (a write site of their own)."""
    r = CliRunner().invoke(field_app, ["run", "--out", str(out), "--samples", str(RUN_SAMPLES), "--plan", "single", "--no-live",
                                       "--frames-every", "2", "--frames", "full", "--json",
                                       *([] if figures else ["--no-figures"]), *args])
    assert "Traceback" not in r.output, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r


def _no_leftovers(folder):
    left = [p.name for p in Path(folder).rglob("*") if p.name.endswith((".tmp", ".tmp.png"))]
    assert not left, f"temporary files left behind: {left}"


# ------------------------------------------------------------- item 1: any errno, no hang
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", sorted(ERRNOS))
def test_a_refused_frame_write_ends_the_run_with_its_reason(tmp_path, monkeypatch, name):
    # the fourth sample's first frame is refused: EIO, EROFS, EDQUOT ... not only ENOSPC (the
    # old writer thread died on anything but an OSError and the session hung on its queue)
    disk = FaultyDisk(monkeypatch, lambda n: n.endswith(".tmp.png"), ERRNOS[name], skip=3 * 3)
    out = tmp_path / "s"
    r = _run(out)
    assert disk.hits and r.exit_code == EXIT_STOPPED, r.output
    assert os.strerror(ERRNOS[name]) in r.stderr and "writing sample 3 failed" in r.stderr
    held = check_records(out)  # the refused sample's other frames are removed with it
    s = check_summary(out, held)
    assert held["lines"] == [0, 1, 2] and s["run"]["not_recorded_samples"][0] == 3
    assert any(os.strerror(ERRNOS[name]) in f for f in s["run"]["faults"])
    _no_leftovers(out)


@pytest.mark.timeout(300)
def test_a_refused_stamps_write_ends_the_run_with_its_reason(tmp_path, monkeypatch):
    # the frame policy "stamps" (the default): sample 0 is kept in full, 1, 2, 3 ... as stamps
    # files; the third stamps file (sample 3) is refused
    disk = FaultyDisk(monkeypatch, lambda n: n.endswith("_stamps.fits.tmp"), errno.ENOSPC, skip=2)
    out = tmp_path / "s"
    r = _run(out, "--frames", "stamps")
    assert disk.hits and r.exit_code == EXIT_STOPPED, r.output
    assert "writing sample 3 failed" in r.stderr
    held = check_records(out)
    assert held["lines"] == [0, 1, 2] and check_summary(out, held)["run"]["not_recorded_samples"][0] == 3
    _no_leftovers(out)


@pytest.mark.timeout(300)
def test_a_writer_that_raises_anything_does_not_hang_the_run(tmp_path, monkeypatch):
    real = runner.write_png

    def broken(path, img, mode="rle"):
        if Path(path).name.startswith("000002_"):
            raise ValueError("an encoder bug")
        return real(path, img, mode)

    monkeypatch.setattr(runner, "write_png", broken)
    res = run_twin_session(tmp_path / "s", seed=1, config=RunConfig(samples=12, plan="single", frames="full", figures=False))
    assert "an encoder bug" in res.stopped and res.exit_code() == EXIT_STOPPED
    assert check_records(tmp_path / "s")["lines"] == [0, 1]


# ----------------------------------------------------------- item 3: ENOSPC at every write site
SITES = {
    # site: (which file names fail, how many writes to those files pass first)
    "frame of sample 5": (lambda n: n.endswith(".tmp.png"), 5 * 3),
    "line of sample 5": (lambda n: n == "samples.jsonl", 5),
    "fix record of sample 5": (lambda n: n == "fixes.jsonl", 5),
    "session.json at the end": (lambda n: n == "session.json.tmp", 1),
    "summary.json": (lambda n: n == "summary.json.tmp", 0),
    "summary.txt": (lambda n: n == "summary.txt.tmp", 0),
    "figures": (lambda n: n.startswith("fig"), 0),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("site", sorted(SITES))
def test_a_full_disk_at_every_write_site(tmp_path, monkeypatch, site):
    match, skip = SITES[site]
    disk = FaultyDisk(monkeypatch, match, errno.ENOSPC, skip=skip)
    out = tmp_path / "s"
    r = _run(out, figures=site == "figures")
    assert disk.hits, f"the fault at {site} was never reached"
    assert r.exit_code == EXIT_STOPPED and "No space left on device" in r.stderr, r.output
    monkeypatch.undo()  # the disk has room again: what is there must be readable as it is
    _no_leftovers(out)
    if site.startswith(("frame", "line")):
        held = check_records(out)
        assert held["lines"] == [0, 1, 2, 3, 4]
        check_summary(out, held)
    elif site.startswith("fix record"):
        # the line of sample 5 is on disk without its fix: the summary says so, and counts it
        s = json.loads((out / "summary.json").read_text())
        assert s["samples_recorded"] == 6 and s["fix_records"] == 5
        assert s["records"]["lines_without_fix_record"] == [5] and s["records"]["recording"]["samples"] == 5
        assert "without its fix record" in r.stderr or "fixes.jsonl" in r.stderr
    else:  # all records whole; the summary (or the result in session.json) is what could not be written
        held = check_records(out)
        assert len(held["lines"]) == RUN_SAMPLES
        printed = json.loads(r.stdout.strip().splitlines()[-1])  # the summary is printed all the same
        assert printed["samples_recorded"] == RUN_SAMPLES and printed["fixes_solved"] == held["solved"]
        assert "hil field report" in r.stderr or "session.json" in r.stderr
        if site == "figures":
            assert not (out / "fig9_position_error.png").exists() and json.loads(
                (out / "summary.json").read_text())["figures_not_written"]
        # the report writes it when there is room, from the records alone
        rep = CliRunner().invoke(field_app, ["report", str(out), "--json"])
        assert rep.exit_code == 0 and json.loads(rep.stdout.strip().splitlines()[-1])["samples_recorded"] == RUN_SAMPLES


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", ["session.json.tmp", "device.toml.tmp"])
def test_a_full_disk_before_the_first_sample(tmp_path, monkeypatch, name):
    from hil.device import nominal_device, save_device

    cal = tmp_path / "cal.toml"
    save_device(nominal_device(), cal)  # a device file, copied into the session (device.toml.tmp)
    disk = FaultyDisk(monkeypatch, lambda n: n == name, errno.ENOSPC)
    out = tmp_path / "s"
    r = _run(out, "--calibration", str(cal))
    assert disk.hits and r.exit_code == EXIT_STOPPED, r.output
    assert "No space left on device" in r.stderr and name.split(".tmp")[0] in r.stderr
    _no_leftovers(out)
    assert not (out / "samples.jsonl").exists() and not (out / name.split(".tmp")[0]).exists()


@pytest.mark.timeout(120)
def test_a_full_disk_at_the_first_line_solves_nothing_and_says_so(tmp_path, monkeypatch):
    disk = FaultyDisk(monkeypatch, lambda n: n == "samples.jsonl", errno.ENOSPC)
    out = tmp_path / "s"
    r = _run(out)
    assert disk.hits and r.exit_code == EXIT_NOTHING_SOLVED, r.output
    assert "writing sample 0 failed" in r.stderr and "no sample was solved" in r.stderr
    monkeypatch.undo()
    held = check_records(out)
    assert held["lines"] == [] and json.loads((out / "summary.json").read_text())["samples_recorded"] == 0


# ---------------------------------------------------------------------- real limits
SCRIPT = """
import json, resource, signal, sys
import field.recording
from field.runner import RunConfig
from field.twin import run_twin_session
# rerun's file writer, refused by the full disk, may take no more data: Recorder.close then waits
# out its timeout twice (flush, then disconnect), 10 s each by default. What is checked is that
# the run ends saying so, not how long it waits: 2 s each here.
_close = field.recording.Recorder.close
field.recording.Recorder.close = lambda self, timeout_s=2.0: _close(self, timeout_s)
if len(sys.argv) > 4:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[4]), resource.RLIM_INFINITY))
plenty = lambda path: type("U", (), {"free": 10 ** 12})()  # the disk says it has room: the kernel decides
res = run_twin_session(sys.argv[1], seed=1, disk_usage=plenty if sys.argv[3] == "lie" else __import__("shutil").disk_usage,
                       config=RunConfig(samples=int(sys.argv[2]), plan="single", frame_every=1, reserve_bytes=0,
                                        frames="full"))
print(json.dumps(res.as_dict()))
sys.exit(res.exit_code())
"""


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")


@pytest.mark.timeout(300)
def test_a_file_size_limit_cuts_the_recording_and_the_session_goes_on(tmp_path):
    # RLIMIT_FSIZE of 2.5 MB: rerun's own writer thread is refused (EFBIG) after a few samples
    # with every frame in the recording; the frames (0.6 MB each) and lines still fit
    out = tmp_path / "s"
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(out), "12", "honest", str(2_500_000)], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=280)
    assert r.returncode == EXIT_STOPPED, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["recorded"] == 12 and any("recording" in f for f in res["faults"])
    held = check_records(out, killed=True, recording_lag=12)  # the recording is a prefix of the fixes
    assert held["lines"] == held["fixes"] == list(range(12)) and 0 < len(held["recording"]) < 12
    s = json.loads((out / "summary.json").read_text())
    rec = s["records"]["recording"]
    assert rec["samples"] == len(held["recording"]) and rec["samples_missing"] == sorted(set(range(12)) - held["recording"])
    assert not rec["files"][0]["complete"]  # refused before its footer: read up to its last whole message


def _unshare_ok() -> bool:
    if not shutil.which("unshare"):
        return False
    import tempfile

    probe = Path(tempfile.gettempdir()) / f"hil-unshare-{os.getpid()}"
    probe.mkdir(exist_ok=True)
    try:
        r = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=1m tmpfs {probe}"],
                           capture_output=True, timeout=20)
        return r.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False
    finally:
        probe.rmdir()


needs_tmpfs = pytest.mark.skipif(not _unshare_ok(), reason="no private mount namespace here (unshare -rm) for a tmpfs")


def _on_tmpfs(tmp_path, options: str, samples: int, lie: bool) -> tuple[subprocess.CompletedProcess, Path]:
    """The session in a private tmpfs mounted with ``options``, copied out afterwards."""
    mnt, keep = tmp_path / "mnt", tmp_path / "copy"
    mnt.mkdir()
    keep.mkdir()
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    py = f"{sys.executable} {script} {mnt}/s {samples} {'lie' if lie else 'honest'}"
    sh = f"mount -t tmpfs -o {options} tmpfs {mnt} && {{ {py}; rc=$?; cp -a {mnt}/s {keep}/ 2>/dev/null; exit $rc; }}"
    r = subprocess.run(["unshare", "-rm", "sh", "-c", sh], cwd=ROOT, env=_env(), capture_output=True, text=True,
                       timeout=280)
    return r, keep / "s"


@needs_tmpfs
@pytest.mark.timeout(300)
def test_a_tmpfs_out_of_inodes(tmp_path):
    # 40 inodes: a few samples' frames, then every new file is refused (ENOSPC), frames first,
    # and at the end the summary's temporary file too: the records agree and the run says so
    r, out = _on_tmpfs(tmp_path, "size=200m,nr_inodes=40", 30, lie=True)
    assert r.returncode in (EXIT_STOPPED, EXIT_NOTHING_SOLVED), r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert any("No space left on device" in f for f in res["faults"]) and 0 < res["recorded"] < 30
    held = check_records(out)  # appending to the files needs no inode: they all agree
    assert held["lines"] == held["fixes"] == list(range(res["recorded"]))
    _no_leftovers(out)


@needs_tmpfs
@pytest.mark.timeout(600)
@pytest.mark.parametrize("seed", range(3))
def test_a_tmpfs_that_fills_at_a_random_moment(tmp_path, seed):
    # a tmpfs of 10-30 MB, the disk check blinded: ENOSPC comes from the kernel at whatever
    # write is next (a frame, a line, a fix, the recording, session.json, the summary)
    size = random.Random(seed).randint(10, 30)
    r, out = _on_tmpfs(tmp_path, f"size={size}m", 25, lie=True)
    assert r.returncode in (EXIT_STOPPED, EXIT_NOTHING_SOLVED), r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["faults"] and res["recorded"] < 25
    held = check_records(out, killed=True, recording_lag=25)
    assert len(held["lines"]) == res["recorded"] and len(held["fixes"]) >= res["recorded"] - 1
    _no_leftovers(out)


@pytest.mark.timeout(120)
def test_a_disk_that_hangs_does_not_hang_the_run(tmp_path, monkeypatch):
    # the fifth sample's frame write never returns (a dead network disk): the run gives the
    # writer writer_timeout_s, then ends, saying so, instead of waiting for good
    import threading

    release = threading.Event()
    real = runner.write_png

    def hanging(path, img, mode="rle"):
        if Path(path).name.startswith("000004_"):
            release.wait(60)
        return real(path, img, mode)

    monkeypatch.setattr(runner, "write_png", hanging)
    try:
        res = run_twin_session(tmp_path / "s", seed=1,
                               config=RunConfig(samples=40, plan="single", frame_every=0, writer_timeout_s=3.0,
                                                                frames="full"))
    finally:
        release.set()
    assert any("did not finish" in f for f in res.faults) and res.exit_code() == EXIT_STOPPED
    assert res.recorded == 4 and res.not_recorded["writer stuck"] >= 1 and res.summary is None
