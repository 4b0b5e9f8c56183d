"""The Rerun recording of a field session (``session.rrd``), written while the session runs.

Built on rerun-sdk 0.41: a :class:`rerun.RecordingStream` of its own (not the global one)
saved to a file with ``RecordingStream.save``. The data is streamed to the file as it is logged,
and :class:`Recorder` flushes it at least every ``flush_s`` seconds, so a killed run or a full
disk loses at most that much; :meth:`Recorder.close` writes the footer.

Reading back (:func:`read_recording`) uses ``rerun.chunk.RrdReader``. That reader refuses a file
whose last message is torn (a kill -9 or a full disk cuts it anywhere), so the file is first
scanned message by message (:func:`scan_rrd`: the 12-byte stream header ``RRF2``, version and
options, then messages of a 16-byte header, kind and length as little-endian u64, and the
payload; kind 0 is the end marker before the footer), and a torn file is read up to the end of
its last complete message. The Rerun viewer's own loader does the same with a torn file.

A resumed session (``hil field run --resume``) writes the new samples to another segment,
``session-2.rrd``, ``session-3.rrd``, ... (an RRD file cannot be appended to once it has its
footer) with the same recording id, so that the viewer opened on all of them
(``rerun FOLDER/session*.rrd``) shows one recording; :func:`recording_files` lists them.

Timelines: ``sample`` (sequence: the sample number) and ``device_time`` (timestamp: the
sample's UTC as the devices' clock stamped it).

Entities (units in the names; angles in degrees unless they say arcsec):

* ``cameras/<cam>/image``: the frame as JPEG (``rr.EncodedImage``), every ``frame_every``-th
  sample (0: never, 1: all), stretched from 16 bits for display: background (median) -2 sigma
  to +40 sigma, square-root scale; ``cameras/<cam>/centroids``: the stars detected in it;
* ``cameras/<cam>/stars``: the identified stars (``Points2D``, labels ``HIP n Vmag``; used in
  the fit green, rejected red) and ``cameras/<cam>/residuals``: their residual vectors
  (``Arrows2D``, observed minus predicted pixel through the solved attitude, scaled by
  ``residual_scale`` to be seen), with the frames;
* ``fix/latitude_deg``, ``fix/longitude_deg``, ``fix/azimuth_deg`` (geodetic),
  ``fix/astronomic/...`` (the same before eqs. 11-12), ``fix/stars_used``,
  ``fix/residual_rms_arcsec``;
* ``fix/azimuth0_deg``: the geodetic azimuth of X_B at turntable 0, the fix's azimuth minus the
  sample's turntable angle (the encoder's, else the plan's), wrapped into [0, 360): the quantity
  that should stay constant over the session while ``fix/azimuth_deg`` jumps with the table;
  ``fix/azimuth0_deviation_arcsec``: its deviation (wrapped, arcsec) from the running median of
  the values this recording holds so far (:func:`azimuth0_deviation_arcsec`; a resumed session's
  new segment starts its median again), so that arcsecond changes can be seen;
* ``errors/position_m``, ``errors/azimuth_arcsec``: geodetic errors as the summary scores them
  (eqs. 13-14, :class:`hil.score.Scorer`): against the twin's truth on a twin session, else the
  surveyed reference (the azimuth reference is then the reference azimuth plus the encoder angle);
* ``sensors/tilt/rho_deg``, ``sensors/tilt/tau_deg``, ``sensors/met/temperature_c``,
  ``sensors/met/pressure_hpa``, ``sensors/met/humidity_pct``, ``sensors/turntable_deg``;
* ``timing/lateness_ms`` (trigger against schedule), ``timing/solve_ms``;
* ``log``: device errors, reconnects and unsolved samples (``TextLog``);
* ``session``: the session's settings (static ``TextDocument``).

The blueprint puts the three cameras on the left and, on the right, the error plots, the fix,
the sensors (tabs) and the device log.
"""

from __future__ import annotations

import itertools
import math
import mmap
import os
import re
import struct
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

APPLICATION_ID = "celestial-hil-field"
RECORDING = "session.rrd"

#: Scalar entities: (entity path, how to get the value from (line, fix record, errors row)).
SCALARS = (
    "fix/latitude_deg", "fix/longitude_deg", "fix/azimuth_deg",
    "fix/astronomic/latitude_deg", "fix/astronomic/longitude_deg", "fix/astronomic/azimuth_deg",
    "fix/stars_used", "fix/residual_rms_arcsec", "fix/azimuth0_deg",
    "errors/position_m", "errors/azimuth_arcsec",
    "sensors/tilt/rho_deg", "sensors/tilt/tau_deg",
    "sensors/met/temperature_c", "sensors/met/pressure_hpa", "sensors/met/humidity_pct",
    "sensors/turntable_deg", "timing/lateness_ms", "timing/solve_ms",
)


def scalar_values(line: dict, rec: dict, row: dict) -> dict[str, float]:
    """The scalar entities of one sample (entity -> value), from its samples.jsonl line, its
    fix record and its errors (:class:`hil.score.Scorer`); entities without a value are left out.
    Tests compare the recording with these same files."""
    out: dict[str, float] = {}
    if rec.get("ok"):
        g, a = rec["geodetic"], rec["astronomic"]
        out.update({"fix/latitude_deg": g["lat_deg"], "fix/longitude_deg": g["lon_deg"], "fix/azimuth_deg": g["azimuth_deg"],
                    "fix/astronomic/latitude_deg": a["lat_deg"], "fix/astronomic/longitude_deg": a["lon_deg"],
                    "fix/astronomic/azimuth_deg": a["azimuth_deg"], "fix/stars_used": rec["stars_used"],
                    "fix/residual_rms_arcsec": rec["residual_rms_arcsec"]})
        tt = line.get("turntable_deg")
        tt = line.get("plan_turntable_deg") if tt is None else tt
        out["fix/azimuth0_deg"] = (g["azimuth_deg"] - float(tt or 0.0)) % 360.0
        for key, ent in (("position_m", "errors/position_m"), ("azimuth_arcsec", "errors/azimuth_arcsec")):
            if row.get(key) is not None and math.isfinite(row[key]):
                out[ent] = row[key]
        for key, value in (row.get("combined_sigma") or {}).items():  # the combined estimate's 1-sigma, when recomputed
            out[f"combined/sigma/{key}"] = value
        for key, value in (row.get("combined_deflection") or {}).items():  # measured deflection, arcsec
            out[f"combined/deflection/{key}"] = value
    tilt = line.get("tilt_deg")
    if tilt is not None:
        out["sensors/tilt/rho_deg"], out["sensors/tilt/tau_deg"] = tilt[0], tilt[1]
    met = line.get("met")
    if met is not None:
        out["sensors/met/temperature_c"] = met["temperature_c"]
        out["sensors/met/pressure_hpa"] = met["pressure_hpa"]
        out["sensors/met/humidity_pct"] = met["humidity_pct"]
    if line.get("turntable_deg") is not None:
        out["sensors/turntable_deg"] = line["turntable_deg"]
    if line.get("lateness_ms") is not None:
        out["timing/lateness_ms"] = line["lateness_ms"]
    total = (rec.get("timings_ms") or {}).get("total")
    if total is not None:
        out["timing/solve_ms"] = total
    return {k: float(v) for k, v in out.items() if v is not None and math.isfinite(float(v))}


def display_image(frame: np.ndarray) -> np.ndarray:
    """A 16- or 8-bit star frame as 8 bits for display: background (median) - 2 sigma maps to 0,
    + 40 sigma to 255, square-root in between (sigma: 1.4826 MAD of a pixel subsample)."""
    img = np.asarray(frame)
    sub = img[::4, ::4].astype(np.float32)
    bg = float(np.median(sub))
    sigma = max(1.4826 * float(np.median(np.abs(sub - bg))), 1.0)
    t = (img.astype(np.float32) - (bg - 2.0 * sigma)) / (42.0 * sigma)
    return (255.0 * np.sqrt(np.clip(t, 0.0, 1.0))).astype(np.uint8)


def blueprint(cameras: list[str]):
    """The operator's layout: cameras left; errors, fix, sensors (tabs) and the log right."""
    import rerun.blueprint as rrb

    cams = rrb.Vertical(*[rrb.Spatial2DView(origin=f"cameras/{c}", name=c) for c in cameras], name="cameras")
    fix = rrb.Tabs(rrb.TimeSeriesView(origin="fix/latitude_deg", name="latitude (deg)"),
                   rrb.TimeSeriesView(origin="fix/longitude_deg", name="longitude (deg)"),
                   rrb.TimeSeriesView(origin="fix/azimuth_deg", name="azimuth (deg)"),
                   rrb.TimeSeriesView(origin=AZIMUTH0_DEVIATION, name="azimuth at turntable 0, from its median (arcsec)"),
                   rrb.TimeSeriesView(origin="fix/azimuth0_deg", name="azimuth at turntable 0 (deg)"),
                   rrb.TimeSeriesView(origin="fix/stars_used", name="stars used"),
                   rrb.TimeSeriesView(origin="fix/residual_rms_arcsec", name="residual rms (arcsec)"), name="fix")
    sensors = rrb.Tabs(rrb.TimeSeriesView(origin="sensors/tilt", name="tilt (deg)"),
                       rrb.TimeSeriesView(origin="sensors/met/temperature_c", name="temperature (C)"),
                       rrb.TimeSeriesView(origin="sensors/met/pressure_hpa", name="pressure (hPa)"),
                       rrb.TimeSeriesView(origin="sensors/met/humidity_pct", name="humidity (%)"),
                       rrb.TimeSeriesView(origin="sensors/turntable_deg", name="turntable (deg)"),
                       rrb.TimeSeriesView(origin="timing", name="timing (ms)"), name="sensors")
    errors = rrb.Horizontal(rrb.TimeSeriesView(origin="errors/position_m", name="position error (m)"),
                            rrb.TimeSeriesView(origin="errors/azimuth_arcsec", name="azimuth error (arcsec)"))
    right = rrb.Vertical(errors, fix, sensors, rrb.TextLogView(origin="log", name="device log"),
                         row_shares=[3, 3, 3, 2])
    return rrb.Blueprint(rrb.Horizontal(cams, right, column_shares=[2, 3]), collapse_panels=True)

#: The deviation of ``fix/azimuth0_deg`` from its running median (arcsec), not a scalar of one
#: sample: it depends on the samples before it (:func:`azimuth0_deviation_arcsec`).
AZIMUTH0_DEVIATION = "fix/azimuth0_deviation_arcsec"


def azimuth0_deviation_arcsec(history: list[float]) -> float:
    """The last of ``history`` (azimuths of X_B at turntable 0, deg, in sample order) minus the
    median of all of them, wrapped into (-180, 180] deg, in arcsec. The angles are unwrapped
    about the first one, so a median across 0/360 deg is right."""
    d = (np.asarray(history, float) - history[0] + 180.0) % 360.0 - 180.0
    return float(((d[-1] - np.median(d) + 180.0) % 360.0 - 180.0) * 3600.0)


class Recorder:
    """Log a session to ``path`` as it runs (see the module docstring).

    device: the device the solver uses (cameras, for the residual vectors). solver: the
    hil.solve.Solver (its catalogue and apparent places give the predicted star pixels).
    frame_every: frames in the recording every N-th sample (0: none). site, reference, plan:
    written once to the ``session`` document.
    """

    def __init__(self, path, device, *, solver=None, frame_every: int = 10, jpeg_quality: int = 75,
                 site: dict | None = None, reference: dict | None = None, plan=None, residual_scale: float = 200.0,
                 recording_id: str | None = None, bias_deg=(0.0, 0.0), flush_s: float = 1.0):
        import rerun as rr

        self.rr = rr
        self.flush_s = float(flush_s)
        self._last_flush = time.monotonic()
        self.path = Path(path)
        self.device = device
        self.solver = solver
        self.frame_every = int(frame_every)
        self.jpeg_quality = int(jpeg_quality)
        self.residual_scale = float(residual_scale)
        self.bias_deg = (float(bias_deg[0]), float(bias_deg[1]))
        self.site = site or {}
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.recording_id = recording_id
        self.rec.save(str(self.path), default_blueprint=blueprint(device.camera_names))
        self._hip_index = None
        self._azimuth0: list[float] = []
        self._closed = False
        self._static(site, reference, plan)

    # ----------------------------------------------------------------------- static parts
    def _static(self, site, reference, plan) -> None:
        rr = self.rr
        lines = ["# Field session", "", f"solved with the device **{self.device.name}**"
                 + (f" ({self.device.source})" if self.device.source else "")]
        if plan is not None:
            lines.append(f"plan: **{plan.name}** ({plan.source}): " + ", ".join(
                f"{s.samples} at {s.turntable_deg:g} deg" for s in plan.steps))
        if site:
            lines.append(f"site: lat {site.get('lat_deg')} deg, lon {site.get('lon_deg')} deg, h {site.get('height_m')} m, "
                         f"deflection data {site.get('dov_arcsec')} arcsec")
        if reference:
            lines.append(f"reference azimuth of X_B at turntable 0: {reference.get('azimuth_deg')} deg "
                         f"({reference.get('kind', 'geodetic')})")
        lines.append(f"frames every {self.frame_every} samples; residual vectors x{self.residual_scale:g}")
        self.rec.log("session", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        for cam in self.device.cameras:
            self.rec.log(f"cameras/{cam.name}/outline", rr.Boxes2D(mins=[0, 0], sizes=[cam.width, cam.height]),
                         static=True)

    # ----------------------------------------------------------------------- per sample
    def _set_time(self, index: int, utc: str | None) -> None:
        self.rec.set_time("sample", sequence=int(index))
        if utc:
            from hil.timescale import as_utc

            self.rec.set_time("device_time", timestamp=as_utc(utc))

    def log_sample(self, line: dict, frames: dict, fix, row: dict) -> None:
        """Log one sample: its line (samples.jsonl), frames, Fix and errors (:meth:`hil.score.Scorer.one`)."""
        rr = self.rr
        k = int(line["sample"])
        self._set_time(k, line.get("utc"))
        rec = fix.record()
        values = scalar_values(line, rec, row)
        for ent, value in values.items():
            self.rec.log(ent, rr.Scalars(value))
        if "fix/azimuth0_deg" in values:
            self._azimuth0.append(values["fix/azimuth0_deg"])
            self.rec.log(AZIMUTH0_DEVIATION, rr.Scalars(azimuth0_deviation_arcsec(self._azimuth0)))
        for e in line.get("errors", []):
            level = "INFO" if "reconnected" in e else ("WARN" if "warning" in e else "ERROR")
            self.rec.log("log", rr.TextLog(f"sample {k}: {e}", level=level))
        if not fix.ok:
            self.rec.log("log", rr.TextLog(f"sample {k}: not solved: {fix.reason}", level="WARN"))
        show_frames = self.frame_every > 0 and k % self.frame_every == 0
        if show_frames:
            self._log_frames(frames)
            if fix.ok:
                self._log_stars(line, fix)
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._last_flush = time.monotonic()
            self.rec.flush(timeout_sec=0.0)  # on its way to the file; a kill loses at most flush_s

    def _log_frames(self, frames: dict) -> None:
        import cv2

        from hil.centroid import extract_centroids

        rr = self.rr
        for name, img in frames.items():
            if img is None:
                continue
            ok, jpg = cv2.imencode(".jpg", display_image(img), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                self.rec.log(f"cameras/{name}/image", rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
            c = extract_centroids(img, sigma_threshold=5.0, max_stars=60)
            if len(c):
                self.rec.log(f"cameras/{name}/centroids", rr.Points2D(np.column_stack([c.u, c.v]), radii=6.0,
                                                                       colors=[255, 200, 0]))

    def _log_stars(self, line: dict, fix) -> None:
        rr = self.rr
        by_cam: dict[str, list] = {}
        for s in fix.stars:
            by_cam.setdefault(s["camera"], []).append(s)
        predicted = self._predicted(line, fix)
        for name, stars in by_cam.items():
            uv = np.array([[s["u"], s["v"]] for s in stars], float)
            labels = [f"HIP {s['hip']} {s.get('mag', float('nan')):.1f}" for s in stars]
            colors = [[60, 220, 90] if s.get("used", True) else [230, 60, 60] for s in stars]
            self.rec.log(f"cameras/{name}/stars", rr.Points2D(uv, labels=labels, colors=colors, radii=4.0))
            pred = predicted.get(name)
            if pred is not None:
                vec = (uv - pred) * self.residual_scale
                self.rec.log(f"cameras/{name}/residuals", rr.Arrows2D(origins=uv, vectors=vec, colors=colors))

    def _predicted(self, line: dict, fix) -> dict[str, np.ndarray]:
        """Pixel (u, v) of every identified star predicted through the solved attitude, tilt and
        refraction (the solver's own models), by camera; empty without a solver."""
        if self.solver is None or fix.rotation is None:
            return {}
        from hil import frames as fr
        from hil.refraction import Met
        from hil.starfield import observed_level, predict_pixels
        from hil.timescale import as_utc_jd

        if self._hip_index is None:
            self._hip_index = {int(h): i for i, h in enumerate(self.solver.catalog.hip)}
        try:
            idx = np.array([self._hip_index[int(s["hip"])] for s in fix.stars])
            jd = as_utc_jd(line["utc"])
            h = self.site.get("height_m") or 0.0
            ref = self.solver.sky.itrs_unit(jd, site=(math.radians(fix.lat_deg), math.radians(fix.lon_deg), h), index=idx)
            tilt = line["tilt_deg"]
            r_b_a = fr.body_to_level(math.radians(tilt[0] - self.bias_deg[0]), math.radians(tilt[1] - self.bias_deg[1]))
            met = line["met"]
            weather = Met(met["temperature_c"], met["pressure_hpa"], met["humidity_pct"])
            level = observed_level(ref, fix.rotation, weather, self.solver.options.refraction_model)
        except (KeyError, TypeError, ValueError):
            return {}
        out: dict[str, list] = {}
        for s, a in zip(fix.stars, level):
            u, v, _ = predict_pixels(self.device.camera(s["camera"]), a, r_b_a)
            out.setdefault(s["camera"], []).append([float(u[0]), float(v[0])])
        return {k: np.array(v) for k, v in out.items()}

    def log_text(self, index: int | None, level: str, text: str) -> None:
        """A line in the device log (at sample ``index`` when given)."""
        if index is not None:
            self.rec.set_time("sample", sequence=int(index))
        self.rec.log("log", self.rr.TextLog(text, level=level))

    def flush(self) -> None:
        self.rec.flush()

    def close(self, timeout_s: float = 10.0) -> None:
        """Flush everything and write the file's footer, waiting at most ``timeout_s`` for each.
        RuntimeError when rerun's file writer is gone (the disk refused a write): the file then
        holds what reached it, and :func:`read_recording` reads it up to its last complete
        message. rerun's own exit handler would wait on that writer for good, so it is taken
        off (no other recording of the process is left unflushed by this suite)."""
        if self._closed:
            return
        self._closed = True
        problem = ""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # noqa: BLE001 -- rerun raises RuntimeError for a dead or slow writer
            problem = f"{type(exc).__name__}: {exc}"
        closing = threading.Thread(target=self.rec.disconnect, name="rerun-close", daemon=True)
        closing.start()
        closing.join(timeout_s)
        if closing.is_alive():
            self.rr.unregister_shutdown()
            problem = problem or f"its file writer did not finish within {timeout_s:g} s"
        if problem:
            raise RuntimeError(f"{self.path.name} could not be finished ({problem}); it holds what reached the disk")


# ---------------------------------------------------------------------------- reading back
RRD_MAGIC = b"RRF2"
RRD_STREAM_HEADER = 12  # magic, version (4 bytes), encoding options (4 bytes)
RRD_MESSAGE_HEADER = 16  # kind (u64 LE), payload length (u64 LE)
RRD_END = 0  # the end marker, followed by the footer


def recording_files(folder) -> list[Path]:
    """The recording segments of a session folder in order: session.rrd, then session-2.rrd,
    session-3.rrd ... (one a resumed run)."""
    folder = Path(folder)
    segs = []
    for p in folder.glob("session-*.rrd"):
        m = re.fullmatch(r"session-(\d+)\.rrd", p.name)
        if m:
            segs.append((int(m.group(1)), p))
    first = [folder / RECORDING] if (folder / RECORDING).exists() else []
    return first + [p for _, p in sorted(segs)]


def next_segment(folder) -> Path:
    """The file a resumed run records to (session.rrd for the first run)."""
    files = recording_files(folder)
    return Path(folder) / (RECORDING if not files else f"session-{len(files) + 1}.rrd")


def scan_rrd(data: bytes) -> dict:
    """Where the messages of an RRD byte string end (see the module docs).

    Returns {"bytes": size, "complete_bytes": end of the last complete message before the end
    marker (or of the stream header), "messages": complete messages, "ended": the end marker is
    there whole, "torn": bytes after the last complete message that do not make one}. ValueError
    when ``data`` is not an RRD stream."""
    n = len(data)
    if n < RRD_STREAM_HEADER or data[:4] != RRD_MAGIC:
        if n < RRD_STREAM_HEADER and RRD_MAGIC.startswith(data[:4]):
            return {"bytes": n, "complete_bytes": 0, "messages": 0, "ended": False, "torn": n}
        raise ValueError("not a Rerun recording (no RRF2 stream header)")
    off, msgs, ended = RRD_STREAM_HEADER, 0, False
    while off + RRD_MESSAGE_HEADER <= n:
        kind, length = struct.unpack_from("<QQ", data, off)
        end = off + RRD_MESSAGE_HEADER + length
        if end > n:
            break
        if kind == RRD_END:
            ended = True
            break
        off, msgs = end, msgs + 1
    return {"bytes": n, "complete_bytes": off, "messages": msgs, "ended": ended,
            "torn": 0 if ended else n - off}


def recording_status(path) -> dict:
    """What a recording file holds as a file: {"file", "bytes", "complete" (has its end marker
    and footer: closed normally), "readable_bytes", "torn_bytes"}; a missing file has bytes 0."""
    path = Path(path)
    if not path.exists():
        return {"file": path.name, "bytes": 0, "complete": False, "readable_bytes": 0, "torn_bytes": 0}
    with _mapped(path) as data:
        scan = scan_rrd(data)
    return {"file": path.name, "bytes": scan["bytes"], "complete": scan["ended"],
            "readable_bytes": scan["complete_bytes"], "torn_bytes": scan["torn"]}


def store_chunks(reader):
    """The chunks of an RrdReader's recording store, one at a time; none when the file holds no
    recording store yet (cut after the blueprint's messages, before the recording's first)."""
    try:
        yield from reader.stream()
    except ValueError as exc:
        if "No recording store" not in str(exc):
            raise


@contextmanager
def _mapped(path: Path):
    """The bytes of ``path`` mapped read-only (not copied into memory: a night's recording is
    gigabytes); b"" for an empty file."""
    with open(path, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            yield b""
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield data


def _chunks(path: Path):
    """The chunks of one RRD file, one at a time (memory does not grow with the recording), with
    rerun's reader; a torn file up to its last complete message (fed to the reader from memory,
    so a full disk does not stop it)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" on a killed run's file: it is read by a scan
        with _mapped(path) as data:
            scan = scan_rrd(data)
            done = 0  # chunks given before a damaged footer stopped the reader
            if scan["ended"]:
                try:
                    for ch in store_chunks(RrdReader(str(path))):
                        done += 1
                        yield ch
                    return
                except (RuntimeError, ValueError):
                    pass  # a damaged footer: read the messages before it, as below
            if scan["messages"] == 0:
                return
            prefix = data[:scan["complete_bytes"]]
        fd = os.memfd_create("rrd-prefix") if hasattr(os, "memfd_create") else None
        if fd is not None:
            try:
                os.write(fd, prefix)
                del prefix
                yield from itertools.islice(store_chunks(RrdReader(f"/proc/self/fd/{fd}")), done, None)
            finally:
                os.close(fd)
            return
        import tempfile

        with tempfile.NamedTemporaryFile(suffix=".rrd") as tmp:
            tmp.write(prefix)
            tmp.flush()
            del prefix
            yield from itertools.islice(store_chunks(RrdReader(tmp.name)), done, None)


def read_recording(path) -> dict[str, dict]:
    """What a recording holds, with rerun's own reader (``rerun.chunk.RrdReader``). ``path``: a
    .rrd file, a list of them (the segments of a resumed session, :func:`recording_files`), or a
    session folder (all its segments). A file without a footer (a killed run) is scanned whole;
    a torn one is read up to its last complete message (:func:`scan_rrd`).

    Returns {entity path (without the leading '/'): {"sample": int array, "values": list,
    "kind": component name}}: for Scalars the float values, for TextLog the texts, for images
    the JPEG byte counts, for points the number of points, sorted by sample."""
    if isinstance(path, (list, tuple)):
        paths = [Path(p) for p in path]
    elif Path(path).is_dir():
        paths = recording_files(path)
    else:
        paths = [Path(path)]
    out: dict[str, dict] = {}
    for ch in (c for p in paths for c in _chunks(p)):
        if ch.is_static or "sample" not in ch.timeline_names:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        samples = rb.column(names.index("sample")).to_pylist()
        kind, values = _values(rb, names)
        if kind is None:
            continue
        ent = out.setdefault(ch.entity_path.lstrip("/"), {"sample": [], "values": [], "kind": kind})
        ent["sample"].extend(samples)
        ent["values"].extend(values)
    for ent in out.values():
        order = np.argsort(np.asarray(ent["sample"]), kind="stable")
        ent["sample"] = np.asarray(ent["sample"], int)[order]
        ent["values"] = [ent["values"][i] for i in order]
    return out


def _values(rb, names) -> tuple[str | None, list]:
    """(component kind, one value per row) of a chunk's record batch."""
    for col, kind in (("Scalars:scalars", "scalars"), ("TextLog:text", "text"), ("EncodedImage:blob", "image"),
                      ("Points2D:positions", "points"), ("Arrows2D:vectors", "arrows")):
        if col in names:
            data = rb.column(names.index(col)).to_pylist()
            if kind == "scalars":
                return kind, [None if v is None else (v[0] if len(v) == 1 else list(v)) for v in data]
            if kind == "text":
                return kind, [None if v is None else v[0] for v in data]
            if kind == "image":
                return kind, [None if v is None else len(v[0]) for v in data]
            return kind, [None if v is None else len(v) for v in data]
    return None, []
