"""The operator's live view of a running field session (rich): progress, the current fix, the
running error figures (against the twin's truth on a twin session, else the surveyed reference:
the summary's scoring, :class:`hil.score.Scorer`, and the panel says which), and the status of
every device.

:class:`LiveView` implements the four calls :func:`field.runner.run_session` makes on a view
(``start(total, plan)``, ``update(stats)`` with a :class:`field.summary.RunningStats`,
``notice(text)`` for a message such as "stopping" after Ctrl-C, ``stop()``). The screen is redrawn at most ``refresh_hz`` times a second, in rich's own
thread, so a fast session is not slowed by drawing; :func:`render` builds the picture and
is what the tests look at.
"""

from __future__ import annotations

import math
import time

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table


AS = '"'  # arcseconds


def _f(x, fmt: str, unit: str = "") -> str:
    """A number formatted, or an em dash when missing or not finite."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, fmt) + unit


def fix_panel(stats) -> Panel:
    """The current fix: geodetic latitude, longitude, azimuth, stars, residual, mode."""
    fix, line = stats.last_fix, stats.last_line or {}
    t = Table.grid(padding=(0, 2))
    t.add_column(justify="right", style="bold")
    t.add_column()
    if fix is None:
        t.add_row("fix", "waiting for the first sample")
    elif not fix.ok:
        t.add_row(f"sample {fix.sample}", f"[red]not solved[/]: {fix.reason[:110]}")
    else:
        g = fix.geodetic
        t.add_row(f"sample {fix.sample}", f"{fix.utc}  {fix.mode}")
        t.add_row("latitude", f"{g['lat_deg']:.7f} deg")
        t.add_row("longitude", f"{g['lon_deg']:.7f} deg")
        t.add_row("azimuth", f"{g['azimuth_deg']:.6f} deg   (turntable {_f(line.get('turntable_deg'), '.4f', ' deg')})")
        t.add_row("stars", f"{fix.stars_used} used, residual rms {fix.residual_rms_arcsec:.2f}\"")
    return Panel(t, title="current fix", border_style="cyan")


def error_panel(stats) -> Panel:
    """Running eq. 15 figures of the per-fix errors and the combined estimate's errors."""
    run = stats.running()
    t = Table(box=None, padding=(0, 1))
    t.add_column(stats.label, style="bold")
    t.add_column("position", justify="right")
    t.add_column("azimuth", justify="right")
    (pm, pms), (am, ams) = run["position_m"], run["azimuth_arcsec"]
    t.add_row("each fix: M (MS)", f"{_f(pm, '.1f', ' m')} ({_f(pms, '.1f', ' m')})",
              f"{_f(am, '.2f', AS)} ({_f(ams, '.2f', AS)})")
    c = stats.combined
    if c is not None:
        bias = c.get("bias_arcsec")
        t.add_row(f"combined ({c['positions']} pos.)", _f(c["position_m"], ".1f", " m"), _f(c["azimuth_arcsec"], ".2f", AS))
        sig = c.get("sigma")
        if sig:
            t.add_row("combined 1-sigma", _f(sig["position_m"], ".1f", " m"), _f(sig["azimuth_arcsec"], ".2f", AS))
        dov = c.get("deflection")
        if dov:
            t.add_row("deflection measured", f"xi {dov['xi_arcsec']:+.2f}\" +- {dov['sigma_xi_arcsec']:.2f}\"",
                      f"eta {dov['eta_arcsec']:+.2f}\" +- {dov['sigma_eta_arcsec']:.2f}\"")
        if bias is not None:
            t.add_row("bias estimate", f"rho {bias[0]:+.2f}\"", f"tau {bias[1]:+.2f}\"")
    lat = [x for x in stats.lateness if math.isfinite(x)]
    if lat:
        lat_sorted = sorted(lat)
        p99 = lat_sorted[min(len(lat_sorted) - 1, int(0.99 * len(lat_sorted)))]
        t.add_row("trigger lateness", f"p99 {p99:.1f} ms", f"max {lat_sorted[-1]:.1f} ms")
    return Panel(t, title="running errors", border_style="green")


def device_panel(stats) -> Panel:
    """Every device: OK or its error count, reconnects and the last error."""
    t = Table(box=None, padding=(0, 1))
    t.add_column("device", style="bold")
    t.add_column("status")
    t.add_column("errors", justify="right")
    t.add_column("reconnects", justify="right")
    t.add_column("last error", overflow="ellipsis", max_width=70)
    names = list(dict.fromkeys(list(stats.devices) + list(stats.device_errors)))
    for name in names:
        n = stats.device_errors.get(name, 0)
        status = "[green]ok[/]" if n == 0 else "[yellow]recovered[/]" if stats.reconnects.get(name, 0) else "[red]failing[/]"
        t.add_row(name, status, str(n), str(stats.reconnects.get(name, 0)), stats.device_last_error.get(name, ""))
    return Panel(t, title="devices", border_style="magenta")


def render(stats, progress: Progress | None = None) -> Group:
    """The whole live view for ``stats`` (a field.summary.RunningStats)."""
    parts = [] if progress is None else [progress]
    parts += [fix_panel(stats), error_panel(stats), device_panel(stats)]
    return Group(*parts)


class LiveView:
    """The live console view (rich ``Live``); ``console`` defaults to stderr."""

    def __init__(self, console: Console | None = None, refresh_hz: float = 4.0):
        self.console = console or Console(stderr=True)
        self.refresh_hz = refresh_hz
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("left"),
                                 TimeRemainingColumn(), console=self.console)
        self.task = None
        self.started = False
        self.live: Live | None = None
        self.stats = None
        self._t0 = 0.0

    def start(self, total: int, plan) -> None:
        self.started = True
        self.task = self.progress.add_task(f"field session ({plan.name})", total=total, rate="")
        self._t0 = time.perf_counter()
        self.live = Live(self._view(), console=self.console, refresh_per_second=self.refresh_hz, transient=False,
                         get_renderable=self._view)
        self.live.start()

    def _view(self):
        if self.stats is None:
            return Group(self.progress)
        return render(self.stats, self.progress)

    def update(self, stats) -> None:
        self.stats = stats
        dt = max(time.perf_counter() - self._t0, 1e-9)
        self.progress.update(self.task, completed=stats.done, rate=f"{stats.done / dt:.1f} samples/s")

    def notice(self, text: str) -> None:
        """A message above the live view (it stays when the view is redrawn)."""
        self.console.print(f"[yellow]{text}[/]", highlight=False)

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None
