"""The device file (docs/formats.md): what a head is. Read, checked and written here.

A device file holds one ``[[camera]]`` table per camera (intrinsics and mount, docs/conventions.md) and
an ``[inclinometer]`` table with its bias (reading = true tilt + bias). The optional tables
``[turntable]``, ``[met]``, ``[connections]``, ``[uncertainty]`` and ``[limits]`` (hardware-check
limits, :mod:`hil.check.limits`) are kept as they are for the
parts of the suite that use them; any other top-level key is an error, so that a misspelt table is
not ignored.

Every mistake raises :class:`hil.errors.DeviceFileError` naming the file, the key and what was
expected, e.g. ``head.toml: field 'camera[1].focal_length_mm': expected a number in [1.0, 2000.0]
(mm), got '60'``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import tomli_w

from hil.camera import Camera
from hil.errors import DeviceFileError
from hil.tomlcheck import Field, check_table, read_toml

CAMERA_SCHEMA = {
    "name": Field("str", required=True),
    "resolution": Field("floats", required=True, length=2, lo=16, hi=20000, unit="pixels"),
    "pixel_size_um": Field("float", required=True, lo=0.5, hi=50.0, unit="um"),
    "focal_length_mm": Field("float", required=True, lo=1.0, hi=2000.0, unit="mm"),
    "principal_point_px": Field("floats", required=True, length=2, lo=-1e4, hi=2e4, unit="px"),
    "distortion": Field("floats", length=5, lo=-10.0, hi=10.0, unit="OpenCV k1, k2, p1, p2, k3"),
    "azimuth_deg": Field("float", required=True, lo=-360.0, hi=360.0, unit="deg"),
    "elevation_deg": Field("float", required=True, lo=-90.0, hi=90.0, unit="deg"),
    "roll_deg": Field("float", lo=-360.0, hi=360.0, unit="deg"),
    "sigma": Field("table"),
}

INCLINOMETER_SCHEMA = {
    "bias_deg": Field("floats", length=2, lo=-10.0, hi=10.0, unit="deg"),
    "sigma_deg": Field("floats", length=2, lo=0.0, hi=10.0, unit="deg, 1-sigma of a reading"),
    "bias_sigma_deg": Field("floats", length=2, lo=0.0, hi=10.0, unit="deg, 1-sigma of the bias"),
}

TOP_SCHEMA = {
    "camera": Field("tables", required=True),
    "inclinometer": Field("table"),
    "turntable": Field("table"),
    "met": Field("table"),
    "connections": Field("table"),
    "uncertainty": Field("table"),
    "limits": Field("table"),
    "name": Field("str"),
    "description": Field("str"),
}


@dataclass(frozen=True)
class Device:
    """A head: its cameras and sensor calibration (angles in degrees, as in the file)."""

    cameras: tuple[Camera, ...]
    inclinometer_bias_deg: tuple[float, float] = (0.0, 0.0)
    inclinometer: dict = field(default_factory=dict)
    tables: dict = field(default_factory=dict)
    name: str = ""
    source: str = ""

    def camera(self, name: str) -> Camera:
        """The camera called ``name``; DeviceFileError if there is none."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        names = ", ".join(c.name for c in self.cameras)
        raise DeviceFileError(f"no camera '{name}' in the device file (it has: {names})", file=self.source or None)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def with_cameras(self, cameras) -> "Device":
        return replace(self, cameras=tuple(cameras))

    def with_bias(self, bias_deg) -> "Device":
        return replace(self, inclinometer_bias_deg=(float(bias_deg[0]), float(bias_deg[1])))

    def to_dict(self) -> dict:
        """The device file as a TOML-ready dict."""
        cams = []
        for c in self.cameras:
            d = {
                "name": c.name,
                "resolution": [int(c.resolution[0]), int(c.resolution[1])],
                "pixel_size_um": float(c.pixel_size_um),
                "focal_length_mm": float(c.focal_length_mm),
                "principal_point_px": [float(c.principal_point_px[0]), float(c.principal_point_px[1])],
                "distortion": [float(x) for x in c.distortion],
                "azimuth_deg": float(c.azimuth_deg),
                "elevation_deg": float(c.elevation_deg),
                "roll_deg": float(c.roll_deg),
            }
            d.update(c.extra)
            cams.append(d)
        out: dict = {}
        if self.name:
            out["name"] = self.name
        out["camera"] = cams
        inc = dict(self.inclinometer)
        inc["bias_deg"] = [float(self.inclinometer_bias_deg[0]), float(self.inclinometer_bias_deg[1])]
        out["inclinometer"] = inc
        out.update(self.tables)
        return out


def nominal_device(focal_length_mm: float = 60.58) -> Device:
    """The paper's nominal head (section 3): three 1024x768, 4.65 um cameras at A_i = 0, 120,
    240 deg, E_i = 45 deg, no distortion, principal point at the image centre.

    The default focal length gives a 4.5 x 3.375 deg field: f = 1024 * 4.65 um / (2 tan 2.25 deg).
    """
    cams = tuple(
        Camera(name=f"cam{i}", focal_length_mm=focal_length_mm, azimuth_deg=120.0 * i, elevation_deg=45.0)
        for i in range(3)
    )
    return Device(cameras=cams, name="nominal three-FOV head")


def parse_device(data: dict, source="<memory>") -> Device:
    """Check a device dict (as read from TOML) and build a :class:`Device`."""
    top = check_table(data, TOP_SCHEMA, "", source, DeviceFileError)
    cams = []
    seen = set()
    if not top["camera"]:
        raise DeviceFileError("at least one [[camera]] table is needed", file=source, field="camera")
    for i, table in enumerate(top["camera"]):
        c = check_table(table, CAMERA_SCHEMA, f"camera[{i}]", source, DeviceFileError)
        if c["name"] in seen:
            raise DeviceFileError(f"duplicate camera name '{c['name']}'", file=source, field=f"camera[{i}].name")
        seen.add(c["name"])
        extra = {"sigma": c["sigma"]} if "sigma" in c else {}
        cams.append(
            Camera(
                name=c["name"],
                resolution=(int(c["resolution"][0]), int(c["resolution"][1])),
                pixel_size_um=c["pixel_size_um"],
                focal_length_mm=c["focal_length_mm"],
                principal_point_px=tuple(c["principal_point_px"]),
                distortion=tuple(c.get("distortion", [0.0] * 5)),
                azimuth_deg=c["azimuth_deg"],
                elevation_deg=c["elevation_deg"],
                roll_deg=c.get("roll_deg", 0.0),
                extra=extra,
            )
        )
    inc = check_table(top.get("inclinometer", {}), INCLINOMETER_SCHEMA, "inclinometer", source, DeviceFileError)
    bias = tuple(inc.pop("bias_deg", [0.0, 0.0]))
    tables = {k: top[k] for k in ("turntable", "met", "connections", "uncertainty", "limits") if k in top}
    return Device(
        cameras=tuple(cams),
        inclinometer_bias_deg=bias,
        inclinometer=inc,
        tables=tables,
        name=top.get("name", ""),
        source=str(source),
    )


def load_device(path) -> Device:
    """Read and check a device file (TOML)."""
    path = Path(path)
    return parse_device(read_toml(path, DeviceFileError), source=path)


def save_device(device: Device, path) -> Path:
    """Write a device file (TOML) that :func:`load_device` reads back to the same device."""
    path = Path(path)
    path.write_text(tomli_w.dumps(device.to_dict()), encoding="utf-8")
    return path
