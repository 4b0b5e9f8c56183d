"""Every command of the ``hil`` application, for the tests of its grammar and help texts."""

from __future__ import annotations

import typer


def all_commands(app) -> list[tuple[tuple[str, ...], object]]:
    """``[(("calibrate", "plan"), click command), ...]``: every leaf command of a Typer app."""

    def walk(group, path):
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):  # a group (typer's own click classes)
                yield from walk(cmd, path + (name,))
            else:
                yield path + (name,), cmd

    return list(walk(typer.main.get_command(app), ()))
