"""Help texts and error messages print what they say: a device-file table named in brackets
("[connections]", "[turntable]", "[limits]") is not read as Rich markup and dropped."""

from __future__ import annotations

import re

import pytest
import typer
from cli_commands import all_commands
from typer.testing import CliRunner

from hil.cli import app
from hil.cli.common import fail
from hil.errors import HilError

BRACKETED = re.compile(r"\[[a-z_]+\]")


def test_the_tables_named_in_help_texts_exist():
    """The commands whose help names the device file's tables (the ones Rich's markup used to
    swallow: [connections], [turntable], [limits]) are there."""
    words = {w for _, cmd in all_commands(app) for p in cmd.params for w in BRACKETED.findall(getattr(p, "help", "") or "")}
    assert {"[connections]", "[turntable]", "[limits]"} <= words


@pytest.mark.parametrize("path", [p for p, cmd in all_commands(app)
                                  if any(BRACKETED.search(getattr(q, "help", "") or "") for q in cmd.params)
                                  or BRACKETED.search(cmd.help or "")], ids=" ".join)
def test_help_prints_every_bracketed_word(path):
    """``hil ... --help`` prints every "[word]" its help texts contain."""
    cmd = dict(all_commands(app))[path]
    texts = [cmd.help or ""] + [getattr(q, "help", "") or "" for q in cmd.params]
    words = {w for t in texts for w in BRACKETED.findall(t)}
    r = CliRunner().invoke(app, [*path, "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    for w in words:
        assert w in r.output, f"hil {' '.join(path)} --help lost {w}"


def test_error_messages_keep_their_brackets(capsys):
    """fail() prints the exception's text as it is."""
    with pytest.raises(typer.Exit) as exc:
        fail(HilError("--real needs --device with a [connections] table ([bold] is not a style here)"))
    assert exc.value.exit_code == 2
    err = capsys.readouterr().err
    assert "error: --real needs --device with a [connections] table ([bold] is not a style here)" in err


def test_a_command_error_keeps_its_brackets(tmp_path):
    """hil calibrate capture --real without --device: the message names the [connections] table."""
    plan = tmp_path / "p.toml"
    r = CliRunner().invoke(app, ["calibrate", "plan", "--out", str(plan), "--positions", "2", "--frames", "1"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["calibrate", "capture", "--plan", str(plan), "--out", str(tmp_path / "s"), "--real"])
    assert r.exit_code == 2 and "[connections] table" in r.output, r.output
