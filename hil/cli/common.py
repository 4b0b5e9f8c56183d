"""What every ``hil`` command module shares: how a sub-app is made, the two consoles (messages
and progress to stderr, results to stdout), the ``--json`` writer and the one-line error exit
(code 2: bad input)."""

from __future__ import annotations

import json
import sys

import typer
from rich.console import Console
from rich.markup import escape

from hil.errors import EXIT_BAD_INPUT, EXIT_STOPPED, HilError, WriteError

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


def refuse_existing(paths, overwrite: bool, option: str = "--out") -> None:
    """Exit 2 (:func:`fail`) before any work when one of ``paths`` exists and ``overwrite`` is
    not set: a typo in ``--out`` (or the ``option`` that names the file) must not replace an
    earlier result."""
    if overwrite:
        return
    found = [str(p) for p in paths if p.exists()]
    if found:
        fail(f"{found[0]} exists; pass --overwrite to replace it (or choose another {option})")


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


#: The help text of ``--mock/--real`` on every command that opens devices (:func:`uses_twin`).
MOCK_REAL_HELP = ("--mock: the digital twin; --real: the device file's [connections]. Neither: the twin when "
                  "there is no device file or it has no [connections], else the real devices.")


def mock_real_option():
    """The ``--mock/--real`` option (None when neither is given) of every command that opens devices."""
    return typer.Option(None, "--mock/--real", help=MOCK_REAL_HELP, show_default=False)


def _as_device(device_file):
    """A Device from a path, a Device as it is, None for None (HilError naming a bad file)."""
    from hil.device import Device, load_device

    return None if device_file is None else (device_file if isinstance(device_file, Device) else load_device(device_file))


def uses_twin(mock: bool | None, device_file=None, option: str = "--real") -> bool:
    """Whether a command runs on the digital twin, by the one rule of ``--mock/--real``
    (docs/cli.md): ``mock`` True (``--mock``) the twin; False (``--real``) the device file's
    ``[connections]``, a HilError naming the file (and ``option``) when it has none or there is
    no device file; None (neither) the twin only when there is no device file or it has no
    ``[connections]``. ``device_file``: a path, a Device or None."""
    device = _as_device(device_file)
    connections = device is not None and bool(device.tables.get("connections"))
    if mock is False and not connections:
        if device is None:
            raise HilError(f"{option} needs --device FILE with a [connections] table (the real devices' ports)")
        raise HilError(f"{option}: {device.source or 'the device file'} has no [connections] table, so there is no "
                       f"real device to open (without {option} the digital twin is used)")
    return not connections if mock is None else bool(mock)


def mock_cameras_mode(mock: bool | None, mock_cameras: bool) -> bool | None:
    """``--mock/--real`` as ``--mock-cameras`` reads it: the cameras come from the twin and every
    other device from the device file's ``[connections]``, so it is ``--real`` for those; with
    ``--mock`` it is a usage error (HilError)."""
    if not mock_cameras:
        return mock
    if mock:
        raise HilError("--mock-cameras takes the other devices from the device file's [connections]: "
                       "not with --mock (the whole twin)")
    return False


def say_devices(twin: bool, device_file=None, mock: bool | None = None, seed: int | None = None,
                mock_cameras: bool = False) -> None:
    """The one stderr line that says which devices a command runs on, and why (:func:`uses_twin`)."""
    device = _as_device(device_file)
    name = (device.source if device is not None else "") or "the device file"
    if mock_cameras:
        line = f"devices: the digital twin's cameras (seed {seed}), the other devices from the [connections] of {name}"
    elif not twin:
        line = f"devices: the [connections] of {name}" + (" (--real)" if mock is False else "")
    else:
        why = "--mock" if mock else ("no --device: the paper's head" if device is None else f"{name} has no [connections]")
        line = "devices: the digital twin" + (f", seed {seed}" if seed is not None else "") + f" ({why})"
    console.print(escape(line), highlight=False)


def open_devices(device_file=None, mock: bool | None = None, seed: int = SEED_DEFAULT, **twin_options):
    """``(DeviceSet, Twin or None)`` for a command: the twin (build_twin options) or the device
    file's (path or Device) connections, chosen by :func:`uses_twin` from ``mock``."""
    device = _as_device(device_file)
    if uses_twin(mock, device):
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
