"""The one scorer (hil.score.Scorer): the live figure of one fix is the summary's, against the
twin's truth on a twin session and against the surveyed reference otherwise, and says which."""

import numpy as np

from hil.score import Scorer, reference_errors

SITE = {"lat_deg": 43.8, "lon_deg": 125.4, "height_m": 200.0, "dov_arcsec": [3.0, -2.0]}
REF = {"azimuth_deg": 64.0, "kind": "geodetic"}
TRUTH = {"site": {"lat_deg": 43.8004, "lon_deg": 125.3997, "height_m": 201.0},
         "astronomic": {"lat_deg": 43.8012, "lon_deg": 125.3990},
         "azimuth_deg": 64.0011, "azimuth_geodetic_deg": 64.0004}
GEO = {"lat_deg": 43.80045, "lon_deg": 125.39975, "azimuth_deg": 154.0009}
LINE = {"sample": 7, "turntable_deg": 90.0003, "plan_turntable_deg": 90.0,
        "truth": {"azimuth_deg": 154.0015, "azimuth_geodetic_deg": 154.0008}}


class _Tab:
    """The FixTable columns per_fix reads, for one fix."""

    truth_az = np.array([LINE["truth"]["azimuth_deg"]])
    truth_gaz = np.array([LINE["truth"]["azimuth_geodetic_deg"]])
    turntable = np.array([LINE["turntable_deg"]])
    position = np.array([LINE["plan_turntable_deg"]])

    def __len__(self):
        return 1


def _per_fix(scorer):
    g = {k: np.array([v]) for k, v in GEO.items()}
    errs = scorer.per_fix(_Tab(), g["lat_deg"], g["lon_deg"], g["azimuth_deg"], g["lat_deg"], g["lon_deg"],
                          g["azimuth_deg"])
    return {"position_m": float(errs["geodetic_position_m"][0]), "azimuth_arcsec": float(errs["geodetic_azimuth_arcsec"][0])}


def test_one_fix_is_scored_as_the_summary_scores_it():
    for scorer in (Scorer.for_run(SITE, REF, TRUTH), Scorer.for_run(SITE, REF)):
        assert scorer.one(GEO, LINE) == _per_fix(scorer)  # the same floats: one formula
    truth, ref = Scorer.for_run(SITE, REF, TRUTH), Scorer.for_run(SITE, REF)
    assert (truth.kind, truth.label) == ("truth", "against the twin's truth")
    assert (ref.kind, ref.label) == ("reference", "against the surveyed reference")
    assert truth.one(GEO, LINE)["azimuth_arcsec"] == float(abs(154.0008 - 154.0009) * 3600)
    p, a = reference_errors(GEO["lat_deg"], GEO["lon_deg"], GEO["azimuth_deg"], 90.0003, SITE, REF)
    assert ref.one(GEO, LINE) == {"position_m": float(p), "azimuth_arcsec": float(a)}
    assert all(np.isnan(v) for v in truth.one(None, LINE).values())
