"""The docs/ pages' examples run as printed: every ``hil`` line of a page's command blocks (fenced
blocks without a language, or ``sh``/``bash``/``console``; a line ending in ``\\`` goes on on
the next, a trailing ``# comment`` is dropped) is run, in the page's order, in one empty folder a
page, and must exit 0. The README's own block is tests/cli/test_readme_commands.py; this test
uses its size rule (``test_readme_commands.small``) with :data:`DOCS_SMALL` added
(the sizes of commands the README does not show, and the hardware checks' durations).

What a page's commands take as given (a session the reader already has) is made first, with
:data:`GIVEN`; what a line takes as given from before it (``--resume`` of an interrupted
session), just before it, with :data:`BEFORE`. Two markers in a page, an HTML comment on the line before a block's fence:

* ``<!-- docs-test: real head -->``: the block needs the real hardware. Its lines are not run:
  their subcommand's ``--help`` must name every option they use (a renamed option fails here
  too), and the test lists them (:data:`REAL_HEAD` holds the list, so a new one is seen);
  a single line needing the real head says ``(real head)`` in its comment instead;
* ``<!-- docs-test: service -->``: the block (``python -m mocks.bench ...``, the emulators) runs
  in the background until the page's last command, as the page says ("leave it running").

Commands run in-process (typer's runner, the ``hil`` entry point's own app) with the page's
folder as the working directory; a word with ``*`` is expanded there, as the shell would.
"""

from __future__ import annotations

import glob
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import pytest
from typer.testing import CliRunner

from hil.cli import app
import test_readme_commands as readme  # noqa: E402 -- beside this file: its size rule

ROOT = readme.ROOT
DOCS = ROOT / "docs"

#: Sizes of the docs' commands beyond the README's rule (readme.SMALL), same form.
DOCS_SMALL = {("montecarlo", "run"): {"--trials": "200"}, ("montecarlo", "protocols"): {"--trials": "200"},
              ("montecarlo", "astrogeodetic"): {"--trials": "200"}, ("montecarlo", "sweep"): {"--trials": "100"},
              ("check",): {"--inclinometer-s": "20", "--met-s": "30"}}
#: What a page takes as given, made before its commands: {page: [hil command words]}.
GIVEN = {"calibration.md": [["field", "run", "--mock", "--samples", "8", "--no-recording", "--out", "field-night"]]}


def _interrupted(folder: str):
    """Make ``folder`` (a finished session in the page's folder) what a run killed half way
    leaves: the second half of its sample lines and fix records gone."""
    def make(cwd: Path) -> None:
        for name in ("samples.jsonl", "fixes.jsonl"):
            path = cwd / folder / name
            lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
            path.write_text("".join(lines[: len(lines) // 2]), encoding="utf-8")
    return make


#: What a line takes as given from before it, made just before it runs: {line: make(folder)}.
BEFORE = {"hil field run --resume night-01": _interrupted("night-01")}
#: The lines marked as needing the real head, by page (kept here so that a new one is seen).
REAL_HEAD = {
    "bench-guide.md": ["hil check --device head.toml --record runs/2026-12-15-bench.json",
                       "hil check --device head.toml --list-limits"],
    "bring-up.md": ["hil devices list --device head.toml", "hil devices read inclinometer --device head.toml",
                    "hil devices watch met --device head.toml -n 10",
                    "hil check --device head.toml --only connect,inclinometer,met,turntable"],
    "field.md": ["hil field run --device head.toml --out night-01 --site 43.845833 125.404444 201 --dov 2.5 -3.0 "
                 "--reference-azimuth 64.4367"],
}
_FENCE = re.compile(r"^```(\w*)\s*$")
_MARK = re.compile(r"^<!--\s*docs-test:\s*(real head|service)\s*-->\s*$")


def page_commands(page: str) -> list[tuple[str, str]]:
    """[(kind, line)] of a page's command blocks in order: kind "run", "real head" or "service"
    (module docstring); lines not starting with ``hil`` are left out, except a service's."""
    out, block, kind, lang, cont = [], None, "run", "", ""
    lines = (DOCS / page).read_text(encoding="utf-8").splitlines()
    for i, text in enumerate(lines):
        fence = _FENCE.match(text)
        if fence and block is None:
            mark = _MARK.match(lines[i - 1]) if i else None
            block, kind, lang = [], mark.group(1) if mark else "run", fence.group(1)
            continue
        if fence:
            if lang in ("", "sh", "bash", "console"):
                out += block
            block = None
            continue
        if block is None:
            continue
        if text.rstrip().endswith("\\"):
            cont += text.rstrip()[:-1].strip() + " "
            continue
        text, cont = cont + text.strip(), ""
        hash_ = re.search(r"(^|\s+)#\s", text)
        command, comment = (text[:hash_.start()], text[hash_.end():]) if hash_ else (text, "")
        command = command.strip()
        if command.startswith("hil ") or kind == "service":
            block.append(("real head" if "(real head)" in comment else kind, command))
    return out


def pages() -> list[str]:
    return sorted(p.name for p in DOCS.glob("*.md") if any(k == "run" for k, _ in page_commands(p.name)))


def small(words: list[str]) -> list[str]:
    """The README's size rule with :data:`DOCS_SMALL` added; a ``--resume`` goes on with the
    session's own size."""
    if "--resume" in words:
        return list(words)
    with mock.patch.dict(readme.SMALL, DOCS_SMALL):
        return readme.small(words)


def _expand(words: list[str], cwd: Path) -> list[str]:
    out = []
    for w in words:
        found = sorted(glob.glob(w, root_dir=cwd)) if "*" in w else []
        out += found or [w]
    return out


def _options(words: list[str]) -> list[str]:
    return [w.split("=", 1)[0] for w in words if w.startswith("--")]


def _subcommand(words: list[str]) -> list[str]:
    """The command words of a ``hil`` line (up to its first option or argument that is not a
    command): what ``--help`` is asked of."""
    import typer.main

    cmd, out = typer.main.get_command(app), []
    for w in words[1:]:
        sub = getattr(cmd, "commands", {}).get(w)
        if sub is None:
            break
        cmd, out = sub, out + [w]
    return out


def test_the_pages_commands_are_found_and_marked():
    found = {p: [line for kind, line in page_commands(p) if kind == "real head"] for p in sorted(
        q.name for q in DOCS.glob("*.md"))}
    assert {p: v for p, v in found.items() if v} == REAL_HEAD
    assert len(pages()) >= 5
    for page in pages():
        for kind, line in page_commands(page):
            assert not any(c in line for c in "[]|<>") and "FILE" not in line, f"{page}: not a runnable line: {line}"
    assert small(shlex.split("hil montecarlo run b.toml --trials 20000 --out x")) == \
        ["hil", "montecarlo", "run", "b.toml", "--out", "x", "--trials", "200"]


@pytest.mark.parametrize("page", sorted(REAL_HEAD))
def test_the_real_head_commands_name_options_their_command_has(page):
    for line in REAL_HEAD[page]:
        words = shlex.split(line)
        sub = _subcommand(words)
        r = CliRunner().invoke(app, sub + ["--help"], terminal_width=200)
        assert r.exit_code == 0, r.output
        for opt in _options(words):
            assert opt in r.output, f"{page}: {line}: hil {' '.join(sub)} has no {opt}"


#: A page whose service binds the examples' fixed ports (127.0.0.1:5301-5303) shares an xdist
#: worker with the other test that does (tests/cli/test_cli_devices.py), so they never overlap.
_PORTS = pytest.mark.xdist_group("example-device-ports")


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("page", [pytest.param(p, marks=_PORTS) if any(k == "service" for k, _ in page_commands(p))
                                  else p for p in pages()])
def test_every_docs_command_runs_as_printed(page, tmp_path, monkeypatch):
    for name in ("examples", "hil"):   # the pages name the repository's files from its root
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    runner, services = CliRunner(), []
    try:
        for words in GIVEN.get(page, []):
            r = runner.invoke(app, words)
            assert r.exit_code == 0, f"given: hil {' '.join(words)}\n{r.output[-2000:]}"
        for kind, line in page_commands(page):
            if kind == "real head":
                print(f"   (real head, not run)  {line}")
                continue
            words = shlex.split(line)
            if kind == "service":
                proc = subprocess.Popen([sys.executable if words[0] == "python" else words[0]] + words[1:],
                                        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                services.append(proc)
                seen = []
                for out in proc.stdout:
                    seen.append(out)
                    if "running" in out:
                        break
                assert proc.poll() is None, f"{page}: {line} ended: {''.join(seen)}"
                continue
            if line in BEFORE:
                BEFORE[line](tmp_path)
            words = _expand(small(words), tmp_path)
            t0 = time.monotonic()
            r = runner.invoke(app, words[1:])
            print(f"{time.monotonic() - t0:7.1f} s  {' '.join(words)}")  # shown with -s: where the time goes
            assert r.exit_code == 0, f"{page}: {line}\n{r.output[-3000:]}"
    finally:
        for proc in services:
            proc.terminate()
            proc.wait(timeout=10)
