"""The astrogeodetic mode on the twin: sessions at sites and true deflections used nowhere else,
their measured deflection scored against the twin's truth, and ``hil field stations`` read back.

Two small four-position sessions (6 samples a position, no frames kept, no recording) are shared
by every test here:

* "cape": ``hil field run --mock --site -33.9 18.4 50 --true-dov -7.3 4.1`` through the command
  line (the deflection data are the true deflection plus the budget's data error);
* "tromso": :func:`field.twin.run_twin_session` at 69.65 N 18.96 E, 100 m, true deflection
  (+4.6", -9.2"), with the deflection data given (``dov``: what ``--dov`` hands the solver).

Tolerance of measured minus true: 4 times the stated 1-sigma per component. For an honest sigma
that is a two-sided Gaussian false alarm of 6e-5; over twin seeds 1-30 the sigma is honest to
the factor 1.29 (docs/astrogeodetic.md), which leaves 3.1 real sigmas (0.2 %).
"""

from __future__ import annotations

import csv
import json
import math

import pytest
from typer.testing import CliRunner

from hil.cli import app

K_SIGMA = 4.0
SAMPLES = 24  # four positions x 6
CAPE = {"site": (-33.9, 18.4, 50.0), "true_dov": (-7.3, 4.1)}
TROMSO = {"site": (69.65, 18.96, 100.0), "true_dov": (4.6, -9.2), "dov": (5.1, -8.0)}
SMALL = ["--samples", str(SAMPLES), "--frames", "none", "--frames-every", "0", "--no-recording", "--no-live", "--no-figures"]


@pytest.fixture(scope="module")
def stations(tmp_path_factory):
    from field.runner import RunConfig
    from field.twin import run_twin_session

    root = tmp_path_factory.mktemp("stations")
    cape = root / "cape"
    r = CliRunner().invoke(app, ["field", "run", "--mock", "--seed", "7", "--out", str(cape),
                                 "--site", *map(str, CAPE["site"]), "--true-dov", *map(str, CAPE["true_dov"])] + SMALL)
    assert r.exit_code == 0, r.output
    tromso = root / "tromso"
    run_twin_session(tromso, seed=8, config=RunConfig(samples=SAMPLES, frames="none", frame_every=0, recording=False, figures=False),
                     **TROMSO)
    return {"cape": (cape, CAPE), "tromso": (tromso, TROMSO)}


def _read(folder, name):
    return json.loads((folder / name).read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", ["cape", "tromso"])
def test_the_twin_is_at_the_chosen_site_with_the_chosen_deflection(stations, name):
    folder, want = stations[name]
    meta = _read(folder, "session.json")
    lat, lon, h = want["site"]
    truth = meta["truth"]["site"]
    assert (truth["lat_deg"], truth["lon_deg"], truth["height_m"]) == (lat, lon, h)
    assert truth["dov_arcsec"] == list(want["true_dov"])
    # the astronomic position is the geodetic one moved by the true deflection (eq. 11)
    astro = meta["truth"]["astronomic"]
    assert (astro["lat_deg"] - lat) * 3600.0 == pytest.approx(want["true_dov"][0], abs=1e-6)
    assert (astro["lon_deg"] - lon) * 3600.0 * math.cos(math.radians(lat)) == pytest.approx(want["true_dov"][1],
                                                                                             abs=1e-6)
    # what the solver is told: the surveyed site and the deflection data, true + data error or --dov
    site = meta["site"]
    assert (site["lat_deg"], site["lon_deg"], site["height_m"]) == (lat, lon, h)
    err = meta["truth"]["session_draws"]["deflection_error_arcsec"]
    data = want.get("dov") or [t + e for t, e in zip(want["true_dov"], err)]
    assert site["dov_arcsec"] == pytest.approx(list(data), abs=1e-12)
    assert [d - t for d, t in zip(site["dov_arcsec"], want["true_dov"])] == pytest.approx(err, abs=1e-12)
    # what --resume makes the twin again from: the site and deflections are recorded
    from field.twin import field_twin

    made = meta["field"]["twin"]
    assert made["site"] == list(want["site"]) and made["true_dov"] == list(want["true_dov"])
    assert made.get("dov") == (list(want["dov"]) if "dov" in want else None)
    again = field_twin(made["seed"], site=made["site"], true_dov=made["true_dov"], dov=made.get("dov"))
    assert again.site_info() == site and again.session_truth()["site"] == truth
    # the night moves with the site: the paper's local mean solar time (22:22) at its longitude
    from hil.timescale import as_utc
    from mocks.world import CHANGCHUN

    def local_mean_time_h(utc, lon_deg):
        return (utc.hour + utc.minute / 60 + utc.second / 3600 + lon_deg / 15.0) % 24.0

    paper = local_mean_time_h(as_utc("2014-10-10T14:00:00Z"), CHANGCHUN.lon_deg)
    assert local_mean_time_h(as_utc(meta["truth"]["start_utc"]), lon) == pytest.approx(paper, abs=1 / 3600)


@pytest.mark.parametrize("name", ["cape", "tromso"])
def test_measured_deflection_minus_truth_is_within_the_stated_sigma(stations, name):
    folder, want = stations[name]
    d = _read(folder, "summary.json")["combined"]["deflection_measured"]
    assert d["true_arcsec"] == list(want["true_dov"])
    for k, (comp, sig) in enumerate((("xi_arcsec", "sigma_xi_arcsec"), ("eta_arcsec", "sigma_eta_arcsec"))):
        err = d[comp] - want["true_dov"][k]
        # the stated sigma of 24 fixes is a fraction of an arcsec (fix noise ~1" / sqrt(24) plus the
        # positions' disagreement): a sigma of several arcsec would make the check empty
        assert 0.05 < d[sig] < 1.5, d
        assert abs(err) < K_SIGMA * d[sig], (name, comp, err, d[sig])
        assert d["normalised_error"][k] == pytest.approx(err / d[sig], rel=1e-12)
    model = want.get("dov") or _read(folder, "session.json")["site"]["dov_arcsec"]
    assert d["model_arcsec"] == pytest.approx(list(model), abs=1e-12)
    assert d["measured_minus_model_arcsec"] == pytest.approx([d["xi_arcsec"] - model[0], d["eta_arcsec"] - model[1]],
                                                             abs=1e-12)


def test_stations_table_geojson_and_map_read_back(stations, tmp_path):
    from PIL import Image

    folders = {name: f for name, (f, _) in stations.items()}
    args = ["field", "stations", *map(str, folders.values()), "--out", str(tmp_path / "st")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert CliRunner().invoke(app, args).exit_code == 2   # its own files: refused without --overwrite
    r = CliRunner().invoke(app, args + ["--overwrite"])
    assert r.exit_code == 0, r.output
    measured = {n: _read(f, "summary.json")["combined"]["deflection_measured"] for n, f in folders.items()}
    sites = {n: _read(f, "session.json")["site"] for n, f in folders.items()}
    with (tmp_path / "st" / "stations.csv").open(newline="", encoding="utf-8") as fh:
        rows = {row["station"]: row for row in csv.DictReader(fh)}
    assert set(rows) == set(folders)
    for n, row in rows.items():
        d, s = measured[n], sites[n]
        assert float(row["lat_deg"]) == s["lat_deg"] and float(row["lon_deg"]) == s["lon_deg"]
        assert float(row["height_m"]) == s["height_m"]
        for col in ("xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec"):
            assert float(row[col]) == pytest.approx(d[col], rel=1e-12)
        assert [float(row["model_xi_arcsec"]), float(row["model_eta_arcsec"])] == pytest.approx(d["model_arcsec"])
        assert [float(row["residual_xi_arcsec"]), float(row["residual_eta_arcsec"])] == pytest.approx(
            d["measured_minus_model_arcsec"])
        assert int(row["fixes"]) == SAMPLES
        first = json.loads((folders[n] / "samples.jsonl").read_text(encoding="utf-8").splitlines()[0])
        assert row["time_utc"] == first["utc"]  # the night observed, not when the folder was made
        assert row["time_utc"].startswith("2014-10-10T2")
    geo = json.loads((tmp_path / "st" / "stations.geojson").read_text(encoding="utf-8"))
    assert geo["type"] == "FeatureCollection" and len(geo["features"]) == len(folders)
    for feat in geo["features"]:
        p = feat["properties"]
        n = p["station"]
        assert feat["type"] == "Feature" and feat["geometry"]["type"] == "Point"
        # GeoJSON (RFC 7946) positions are [longitude, latitude]
        assert feat["geometry"]["coordinates"] == [sites[n]["lon_deg"], sites[n]["lat_deg"]]
        # every number says its unit in its name
        for key, value in p.items():
            if isinstance(value, float):
                assert key.endswith(("_arcsec", "_m")), key
        assert p["xi_arcsec"] == pytest.approx(measured[n]["xi_arcsec"], rel=1e-12)
        assert p["sigma_eta_arcsec"] == pytest.approx(measured[n]["sigma_eta_arcsec"], rel=1e-12)
        assert p["height_m"] == sites[n]["height_m"]
    with Image.open(tmp_path / "st" / "stations.png") as img:
        assert img.format == "PNG" and img.size == (840, 720)  # 7 x 6 in at 120 dpi
        assert len(img.convert("L").getcolors(1 << 16)) > 10  # drawn on, not blank


@pytest.mark.parametrize("name", ["cape", "tromso"])
def test_what_is_left_of_each_source_is_stated_beside_the_result(stations, name):
    """Four positions cancel the inclinometer bias; the calibration's and the refraction model's
    errors leave what the positions' different star fields do not cancel (field.uncertainty:
    carried through the stars each position used), less than the scatter of 24 fixes; the parts'
    variances add up to the stated sigma's (the covariance is linear in the sources: to
    rounding, 1e-9 relative)."""
    folder, _ = stations[name]
    d = _read(folder, "summary.json")["combined"]["deflection_measured"]
    left = d["budget_left_arcsec"]
    assert set(left) == {"scatter", "calibration", "inclinometer_bias", "refraction_model", "deflection_data"}
    assert left["inclinometer_bias"] == [0.0, 0.0] and left["deflection_data"] == [0.0, 0.0]
    for src in ("calibration", "refraction_model"):
        assert all(0.0 <= v < max(left["scatter"]) for v in left[src]), (src, left)
    for k, sig in enumerate(("sigma_xi_arcsec", "sigma_eta_arcsec")):
        total = math.sqrt(sum(v[k] ** 2 for v in left.values()))
        assert total == pytest.approx(d[sig], rel=1e-4)  # sigma_eta uses cos(phi) of the site, 1e-5 apart
    text = (folder / "summary.txt").read_text(encoding="utf-8")
    assert "left in it of each source" in text and "inclinometer bias 0.00\"/0.00\"" in text


def test_one_position_keeps_the_body_fixed_sources_rotated_to_north_and_east():
    """At one turntable position the inclinometer bias stays whole: an isotropic body error of s
    per axis is s north and s east whatever the azimuth. The calibration's and the refraction
    model's errors (the nominal head's budget sizes, carried through every camera's whole field)
    stay too; the parts add up to the stated sigma."""
    import numpy as np

    from field.plans import combine, lat_lon_deg, level_axes
    from field.summary import deflection_budget
    from field.uncertainty import Systematics, budget_camera_cov, calibration_effect_cov
    from hil.budget import load_budget
    from hil.device import nominal_device

    rng = np.random.default_rng(18)
    n, lat0, lon0 = 20, -33.9, 18.4
    az = np.full(n, 37.0)
    _, _, up = level_axes(np.full(n, lat0), np.full(n, lon0), az)
    up = up + rng.normal(0.0, 1.0 / 206264.8, up.shape)
    lat, lon = lat_lon_deg(up / np.linalg.norm(up, axis=1, keepdims=True))
    comb = combine(lat, lon, az, np.zeros(n))
    device = nominal_device()
    cov = budget_camera_cov(device, load_budget(None))
    syst = Systematics(calibration_effect_cov(device, cov), "test", 4.2, 0.5, (0.7, 0.7), cov, device)
    comb.attach_sigma(syst)
    left = deflection_budget(comb, syst)
    assert left["inclinometer_bias"] == pytest.approx([4.2, 4.2], rel=1e-12)
    assert min(left["calibration"]) > 0.0 and min(left["refraction_model"]) > 0.0
    total = [math.sqrt(sum(v[k] ** 2 for v in left.values())) for k in range(2)]
    assert total == pytest.approx([comb.sigma["lat_arcsec"],
                                   comb.sigma["lon_arcsec"] * math.cos(math.radians(comb.lat_deg))], rel=1e-9)
