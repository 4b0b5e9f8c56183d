"""Replays on several processes and through a Dask scheduler give the records of one process.

Two twin sessions: a four-position night of 85 samples (the turntable moves before samples 22, 43
and 64, and the apparent-place cache is refilled after 60 s, about sample 61: with 20-sample
chunks the boundaries 20, 40, 60 and 80 fall about each move and before and after the refill) and a reversal night with device faults (samples solved without a camera) and the frames
of samples 19, 20 and 39 deleted (not solved, on both sides of chunk boundaries). Every record
is compared as JSON text, byte for byte, without ``timings_ms`` (wall clock: it differs between
two runs in one process too). Small chunks (20 samples) put many
boundaries in each session; a warm-up of 0 makes every chunk's state wrong, so the exact
re-solve is exercised too.
"""

import json

import pytest
from typer.testing import CliRunner

from field.runner import RunConfig
from field.twin import run_twin_session
from hil.cli import app
from hil.replay import ReplayStats, solve_sessions
from mocks.twin import Faults

distributed = pytest.importorskip("distributed")


def _text(record: dict) -> str:
    rec = {k: v for k, v in record.items() if k != "timings_ms"}
    return json.dumps(rec, sort_keys=True, allow_nan=True)


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    root = tmp_path_factory.mktemp("nights")
    a, b = root / "night-01", root / "night-02"
    run_twin_session(a, seed=1, config=RunConfig(samples=85, recording=False, frame_png="stored", figures=False))
    run_twin_session(b, seed=2, faults=Faults(timeout_every={"inclinometer": 71, "cam1": 9}),
                     config=RunConfig(samples=45, plan="reversal", recording=False, frame_png="stored", figures=False))
    for line in (b / "samples.jsonl").read_text().splitlines():  # the samples about a boundary lost
        rec = json.loads(line)
        if rec["sample"] in (19, 20, 39):
            for rel in rec["frames"].values():  # PNGs, or one stamps file for the three cameras
                (b / rel).unlink(missing_ok=True)
    return [a, b]


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as c, distributed.Client(c) as client:
        yield c, client


@pytest.fixture(scope="module")
def one_process(nights):
    return [(i, _text(fix.record())) for i, _, fix in solve_sessions(nights)]


def test_the_sessions_cross_what_a_chunk_must_carry(one_process):
    recs = [json.loads(t) for _, t in one_process]
    assert len(recs) == 130
    assert all(r["mode"] == "tracking" for r in recs if r["ok"])  # the first from the site prior
    assert len({r["p_false"] for r in recs if r["ok"]}) > 100  # p_false depends on each prior
    assert [r["sample"] for r in recs[85:] if not r["ok"]] == [19, 20, 39]
    assert any(r.get("warnings") for r in recs[85:])  # the camera faults


def _of_night(one_process, k):
    """The one-process records of night ``k`` alone, numbered as a replay of that night alone."""
    return [(0, t) for i, t in one_process if i == k]


def test_chunks_on_two_workers_give_the_records_of_one_process(nights, cluster, one_process):
    _, client = cluster
    stats = ReplayStats()
    got = [(i, _text(fix.record())) for i, _, fix in solve_sessions(nights, client=client, chunk=20, warmup=3,
                                                                    stats=stats)]
    assert got == one_process
    assert stats.chunks == 5 + 3  # ceil(85 / 20) + ceil(45 / 20)
    assert stats.resolved_again <= 2  # a warm-up of 3 reaches one process's state (the check would catch it if not)


def test_chunks_without_warm_up_are_solved_again_to_the_records_of_one_process(nights, cluster, one_process):
    """No warm-up: every chunk but the first starts from the site prior, its start state fails the
    check and it is solved again from the exact state. The reversal night (3 chunks, device faults,
    lost frames at both sides of a boundary) exercises it; the first night adds only more of it."""
    _, client = cluster
    stats = ReplayStats()
    got = [(i, _text(fix.record())) for i, _, fix in solve_sessions(nights[1:], client=client, chunk=20, warmup=0,
                                                                    stats=stats)]
    assert got == _of_night(one_process, 1)
    assert stats.chunks == 3 and stats.resolved_again == stats.chunks - 1


def test_hil_solve_through_a_scheduler_and_on_two_workers(nights, cluster, one_process):
    c, _ = cluster
    runner = CliRunner()
    # the scheduler over both nights; --workers (a cluster of its own) over the reversal night
    for folders, extra in ((nights, ["--scheduler", c.scheduler_address]), (nights[1:], ["--workers", "2"])):
        expected = one_process if len(folders) == 2 else _of_night(one_process, 1)
        res = runner.invoke(app, ["solve", *map(str, folders), "--json", *extra])
        assert res.exit_code == 0, res.output
        lines = [json.loads(t) for t in res.stdout.splitlines() if t.startswith("{")]
        if len(folders) > 1:  # one session: its records are those of `hil solve` of that session alone
            assert [r.pop("session") for r in lines] == [str(folders[i]) for i, _ in expected]
        else:
            assert not any("session" in r for r in lines)
        assert [_text(r) for r in lines] == [t for _, t in expected]


def test_field_replay_on_a_scheduler_writes_the_fixes_of_one_process(nights, cluster, tmp_path):
    c, _ = cluster
    runner = CliRunner()
    outs = []
    for name, extra in (("one", []), ("dask", ["--scheduler", c.scheduler_address])):
        res = runner.invoke(app, ["field", "replay", str(nights[1]), "--out", str(tmp_path / name), "--json", *extra])
        assert res.exit_code == 0, res.output
        outs.append([_text(json.loads(t)) for t in (tmp_path / name / "fixes.jsonl").read_text().splitlines()])
    assert len(outs[0]) == 45 and outs[0] == outs[1]
    one, dask = ((tmp_path / n / "summary.json").read_text() for n in ("one", "dask"))
    assert json.loads(one)["fixes_solved"] == json.loads(dask)["fixes_solved"]


def test_out_with_many_sessions_and_bad_workers_are_refused(nights):
    runner = CliRunner()
    res = runner.invoke(app, ["field", "replay", *map(str, nights), "--out", "x"])
    assert res.exit_code == 2 and "--out is for one session" in res.output
    res = runner.invoke(app, ["solve", str(nights[0]), "--workers", "0"])
    assert res.exit_code == 2 and "workers must be an integer >= 1" in res.output
