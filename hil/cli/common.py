"""What every ``hil`` command module shares: how a sub-app is made, the two consoles (messages
and progress to stderr, results to stdout), the ``--json`` writer and the one-line error exit
(code 2: bad input)."""

from __future__ import annotations

import json
import sys

import typer
from rich.console import Console
from rich.markup import escape

from hil.errors import EXIT_BAD_INPUT, EXIT_STOPPED, WriteError

#: The default of every ``--seed`` (the twin's world, the Monte Carlo draws, the hardware tests'
#: twin): one default, so that a command run without it agrees with the others.
SEED_DEFAULT = 1
#: The help text of ``--overwrite`` on every command that writes a folder or a device file.
OVERWRITE_HELP = "Replace what --out already holds (without it an existing result is refused)."
#: ``--workers`` and ``--scheduler`` of every command that runs on Dask (hil.parallel).
WORKERS = typer.Option(1, "--workers", help="Worker processes; > 1 runs on a local Dask cluster.")
SCHEDULER = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler (tcp://host:port).")

console = Console(stderr=True, soft_wrap=True, highlight=False)
out = Console(soft_wrap=True, highlight=False)


def sub_app(help: str) -> typer.Typer:
    """A Typer (sub-)application with the suite's settings: no tracebacks, help when bare, and
    help texts printed as written (``rich_markup_mode=None``: "[connections]" is the device
    file's table, not a Rich tag)."""
    return typer.Typer(help=help, no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                       rich_markup_mode=None)


def print_json(obj) -> None:
    """One ``--json`` result: ``obj`` as one line of strict JSON (:func:`hil.session.json_ready`)
    on stdout (non-JSON values such as paths as their text)."""
    from hil.session import json_ready  # here: numpy is not needed to start the CLI

    sys.stdout.write(json.dumps(json_ready(obj), allow_nan=False, default=str) + "\n")
    sys.stdout.flush()


def fail(exc: Exception, code: int | None = None, stream: Console | None = None):
    """Print ``error: ...`` (the exception names its file and field) and exit with ``code``;
    by default 3 (:data:`hil.errors.EXIT_STOPPED`) for a file that could not be written (disk
    full, I/O: the input was fine) and 2 (bad input) for anything else."""
    say(exc, "error", "bold red", stream)
    if code is None:
        code = EXIT_STOPPED if isinstance(exc, WriteError) else EXIT_BAD_INPUT
    raise typer.Exit(code)


def refuse_existing(paths, overwrite: bool) -> None:
    """Exit 2 (:func:`fail`) before any work when one of ``paths`` exists and ``overwrite`` is
    not set: a typo in ``--out`` must not replace an earlier result."""
    if overwrite:
        return
    found = [str(p) for p in paths if p.exists()]
    if found:
        fail(f"{found[0]} exists; pass --overwrite to replace it (or choose another --out)")


def given_options(ctx: typer.Context, names) -> list[str]:
    """Which of the parameters ``names`` (their Python names) were typed on the command line,
    as ``--option`` spellings (typer carries its own click: the source is compared by name)."""
    found = []
    for name in names:
        if getattr(ctx.get_parameter_source(name), "name", "") == "COMMANDLINE":
            param = next((p for p in ctx.command.params if p.name == name), None)
            found.append(max(param.opts, key=len) if param is not None and param.opts else "--" + name.replace("_", "-"))
    return found


def refuse_options(ctx: typer.Context, names, why: str) -> None:
    """Exit 2 (:func:`fail`) when one of the options ``names`` was given where it does not
    apply: an option silently ignored would make the result look like something it is not."""
    found = given_options(ctx, names)
    if found:
        fail(f"{', '.join(found)} {'does' if len(found) == 1 else 'do'} not apply {why}")


def say(text, label: str = "warning", style: str = "yellow", stream: Console | None = None) -> None:
    """Print ``label: text`` on ``stream`` (default: stderr), the label in ``style`` and the
    text as it is: brackets in it (``[connections]``) are not read as Rich markup."""
    (stream or console).print(f"[{style}]{label}:[/] {escape(str(text))}", highlight=False)


def open_devices(device_file=None, mock: bool = False, seed: int = SEED_DEFAULT, **twin_options):
    """``(DeviceSet, Twin or None)`` for a command: the twin (build_twin options) when ``mock`` or
    when the device file (path or Device) has no ``[connections]``, else its connections."""
    from hil.device import Device, load_device

    device = None if device_file is None else (device_file if isinstance(device_file, Device) else load_device(device_file))
    if mock or device is None or not device.tables.get("connections"):
        from mocks.twin import build_twin

        twin = build_twin(device, seed=seed, **twin_options)
        return twin.devices(), twin
    from drivers.connections import open_device_set

    register_drivers()
    return open_device_set(device), None


def register_drivers() -> None:
    """Register the real drivers and the simulated ones (folder replay camera, ``sim://``)."""
    import drivers.connections  # noqa: F401
    import mocks.folder_camera  # noqa: F401
    import mocks.serial_emulators  # noqa: F401
