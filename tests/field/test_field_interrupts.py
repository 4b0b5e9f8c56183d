"""Ctrl-C, a second Ctrl-C and SIGTERM at many points of a field session: the sample in flight
is never lost, and summary.json, samples.jsonl, the frames, fixes.jsonl and the recording agree
on what was taken (tests/field_records.py).

In-process runs take the signals the way the command does (run_session installs its handlers
in the main thread): after each of the first samples, in the middle of each stage of a
sample's handling (acquisition, solve, frame write, fix write, recording) and at random
moments. Real subprocesses take SIGINT, two SIGINTs, three SIGINTs and SIGTERM through the
`hil field run` command, at random moments.
"""

import json
import os
import random
import signal
import threading
import time

import pytest

import field.runner as runner
import hil.capture
from field.recording import Recorder
from field.runner import RunConfig
from field.twin import field_twin, run_twin_session
from field_records import check_records, check_summary, start_realtime, wait_lines
from hil.dov import ConstantDeflection
from hil.errors import EXIT_INTERRUPTED, EXIT_NOTHING_SOLVED, EXIT_TERMINATED
from hil.resolve import Resolver
from hil.session import JsonLines
from hil.solve import Solver

CONFIG = dict(plan="single", frame_every=2, frames="full", figures=False)  # every frame a PNG: the frame writes are tested


@pytest.fixture(scope="module")
def solver():
    """One solver for the twin of seed 1 (its catalogue is loaded once for all the runs)."""
    twin = field_twin(1)
    return Solver(twin.nominal, dov=ConstantDeflection(*twin.site_info()["dov_arcsec"]))


@pytest.fixture
def late_signals():
    """A SIGINT or SIGTERM that comes after run_session has put the previous handlers back is
    counted here instead of ending the test run."""
    got = []
    old = {s: signal.signal(s, lambda signum, frame: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    yield got
    for s, h in old.items():
        signal.signal(s, h)


def _agree(out, res):
    """The records agree, the summary says so, and the run's own account is the files'."""
    held = check_records(out)
    s = check_summary(out, held)
    assert res.recorded == len(held["lines"]) == res.taken - sum(res.not_recorded.values())
    assert res.fix_records == len(held["fixes"]) and res.solved == held["solved"]
    assert len(res.lateness_ms) == res.recorded
    return held, s


@pytest.mark.parametrize("after", [0, 1, 2, 3, 5, 8])
def test_ctrl_c_after_each_of_the_first_samples(tmp_path, solver, late_signals, after):
    def interrupt(result, line, fix):
        if line["sample"] == after:
            raise KeyboardInterrupt  # what Ctrl-C raised in the old loop: now a stop request

    out = tmp_path / "s"
    res = run_twin_session(out, seed=1, solver=solver, on_sample=interrupt, config=RunConfig(samples=40, **CONFIG))
    held, s = _agree(out, res)
    # the samples taken when the stop came are all recorded and solved: the one handled, those
    # queued (6) and the one acquisition was taking
    assert after + 1 <= len(held["lines"]) <= after + 1 + 6 + 1 and held["solved"] == len(held["lines"])
    assert res.interrupted and res.signal == "SIGINT" and res.exit_code() == EXIT_INTERRUPTED
    assert s["run"]["stopped"] == "interrupted (Ctrl-C, SIGINT)"


def _signal_self(sig=signal.SIGINT, times=1):
    for _ in range(times):
        os.kill(os.getpid(), sig)


POINTS = {
    # (module or class, attribute): where in a sample's handling the signal lands
    "acquisition": (hil.capture, "read_devices"),  # the acquisition loop's read (hil.capture.acquire)
    "solve": (Resolver, "solve"),
    "frame write": (runner, "write_png"),
    "fix write": (JsonLines, "write"),
    "recording": (Recorder, "log_sample"),
}


@pytest.mark.parametrize("point", sorted(POINTS))
@pytest.mark.parametrize("sample", [0, 4])
def test_a_signal_in_the_middle_of_a_sample_loses_nothing(tmp_path, solver, late_signals, monkeypatch, point, sample):
    owner, name = POINTS[point]
    original = getattr(owner, name)
    sent = []

    def wrapped(*args, **kwargs):
        n = _sample_of(args, kwargs)
        if n == sample and not sent:
            sent.append(n)
            _signal_self()  # lands in the main thread wherever it is, in whatever thread this runs
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)
    out = tmp_path / "s"
    res = run_twin_session(out, seed=1, solver=solver, config=RunConfig(samples=40, **CONFIG))
    assert sent == [sample] and res.interrupted and res.signal == "SIGINT"
    held, _ = _agree(out, res)
    assert sample in held["lines"] and held["solved"] == len(held["lines"])
    assert len(held["lines"]) <= sample + 1 + 6 + 1 + 8  # queue, the one being taken, the writer's queue


def _sample_of(args, kwargs):
    """The sample number a wrapped call is about (read_devices: its index; the others: a line,
    a fix record, a frame path or a Fix)."""
    for a in list(args) + list(kwargs.values()):
        if isinstance(a, int) and not isinstance(a, bool):
            return a
        if isinstance(a, dict) and isinstance(a.get("sample"), int):
            return a["sample"]
        name = getattr(a, "name", None)
        if isinstance(name, str) and name[:6].isdigit() and name.endswith(".png"):
            return int(name[:6])
    return None


def test_two_ctrl_c_write_what_was_taken_without_solving_it(tmp_path, solver, late_signals):
    def twice(result, line, fix):
        if line["sample"] == 2:
            _signal_self(times=2)

    out = tmp_path / "s"
    res = run_twin_session(out, seed=1, solver=solver, on_sample=twice, config=RunConfig(samples=40, **CONFIG))
    held, s = _agree(out, res)
    fixes = [json.loads(t) for t in (out / "fixes.jsonl").read_text().splitlines()]
    assert [f["sample"] for f in fixes if f["ok"]] == [0, 1, 2]  # solved before the second request
    later = [f for f in fixes if f["sample"] > 2]
    assert all("stopped twice" in f["reason"] for f in later)  # written, and saying why not solved
    assert s["lost"]["total"] == len(later) and res.exit_code() == EXIT_INTERRUPTED


def test_sigterm_is_reported_as_sigterm(tmp_path, solver, late_signals):
    def term(result, line, fix):
        if line["sample"] == 3:
            _signal_self(signal.SIGTERM)

    out = tmp_path / "s"
    res = run_twin_session(out, seed=1, solver=solver, on_sample=term, config=RunConfig(samples=40, **CONFIG))
    _, s = _agree(out, res)
    assert res.signal == "SIGTERM" and s["run"]["stopped"] == "terminated (SIGTERM)"
    assert res.exit_code() == EXIT_TERMINATED


@pytest.mark.parametrize("seed", range(6))
def test_signals_at_random_moments(tmp_path, solver, late_signals, seed):
    rng = random.Random(seed)
    sig = rng.choice([signal.SIGINT, signal.SIGTERM])
    times = rng.choice([1, 1, 2])
    delay = rng.uniform(0.0, 4.0)

    class View:  # the timer runs only while the session does
        timer = None

        def start(self, total, plan):
            self.timer = threading.Timer(delay, _signal_self, (sig, times))
            self.timer.start()

        def update(self, stats): ...

        def notice(self, text): ...

        def stop(self):
            self.timer.cancel()

    out = tmp_path / "s"
    res = run_twin_session(out, seed=1, solver=solver, view=View(), config=RunConfig(samples=25, **CONFIG))
    held, s = _agree(out, res)
    if res.interrupted:
        assert res.signal == ("SIGTERM" if sig == signal.SIGTERM else "SIGINT")
        want = EXIT_NOTHING_SOLVED if not held["solved"] else (
            EXIT_TERMINATED if sig == signal.SIGTERM else EXIT_INTERRUPTED)
        assert res.exit_code() == want
    else:  # the signal came after the end (a fast machine)
        assert len(held["lines"]) == 25 and res.exit_code() == 0


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", ["SIGINT", "SIGINT x2", "SIGTERM", "SIGINT x3"])
def test_signals_through_the_command(tmp_path, case):
    rng = random.Random(case)
    out = tmp_path / "s"
    proc = start_realtime(out, 500, figures=True)  # a signal may land while they are drawn
    sig = signal.SIGTERM if case == "SIGTERM" else signal.SIGINT
    times = int(case[-1]) if "x" in case else 1
    try:
        wait_lines(out / "samples.jsonl", rng.randint(3, 9), proc)
        time.sleep(rng.uniform(0.0, 0.2))  # not in step with the samples
        for _ in range(times):
            proc.send_signal(sig)
            time.sleep(rng.uniform(0.0, 0.05))
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = stderr.decode()
    assert proc.returncode == (EXIT_TERMINATED if sig == signal.SIGTERM else EXIT_INTERRUPTED), err
    assert "Traceback" not in err
    if times == 3 and "stopped at once" in err:
        # ends at once: the records are those a kill leaves, and the report reads them
        assert not (out / "summary.json").exists()
        held = check_records(out, killed=True, recording_lag=8)
        from field.summary import write_summary

        s = write_summary(out, figures=False)
        assert s["samples_recorded"] == len(held["lines"]) and s["fix_records"] == len(held["fixes"])
        return
    # Three SIGINTs sent 0-50 ms apart may reach the handler as two (or one): Python runs a
    # handler once for the signals of one kind that arrived before it could run, which happens on
    # a busy machine; or the run may have ended before the third. Then the records are those of
    # a graceful stop, checked below. The third request itself: test_third_request_stops_at_once.
    held = check_records(out)
    s = check_summary(out, held)
    assert s["run"]["signal"] == ("SIGTERM" if sig == signal.SIGTERM else "SIGINT")
    assert "interrupted before the first sample" not in err and "combined estimate" in stdout.decode()
    if times == 2:
        assert "again" in err  # the second request is acknowledged


def test_third_request_stops_at_once():
    """The requests counted one by one (the command's handler, called as the signals would call
    it): the first two set the stop and say what comes next, the third raises KeyboardInterrupt
    and puts the previous handlers back."""
    notices = []
    stop = threading.Event()
    before = signal.getsignal(signal.SIGINT)
    with runner.StopRequests(stop, notices.append) as requests:
        assert signal.getsignal(signal.SIGINT) == requests._handler
        requests._handler(signal.SIGINT, None)
        assert stop.is_set() and requests.count == 1 and notices[-1].startswith("SIGINT: stopping")
        requests._handler(signal.SIGTERM, None)
        assert requests.count == 2 and notices[-1].startswith("SIGTERM again") and requests.signal == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            requests._handler(signal.SIGINT, None)
        assert signal.getsignal(signal.SIGINT) == before and len(notices) == 2
    assert signal.getsignal(signal.SIGINT) == before
