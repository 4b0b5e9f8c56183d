"""The identification front end the solver and the calibration fit share (hil.starfield)."""

from types import SimpleNamespace

import numpy as np

from hil import frames as fr
from hil.device import nominal_device
from hil.refraction import Met, remove_refraction
from hil.starfield import boresights_level, level_rays

RNG = np.random.default_rng(11)


class _Cents(SimpleNamespace):
    """Centroids as the pipeline reads them: ``u``, ``v`` and a length."""

    def __len__(self):
        return len(self.u)


def _centroids(cam, n):
    return _Cents(u=RNG.uniform(0, cam.width - 1, n), v=RNG.uniform(0, cam.height - 1, n))


def test_level_rays_are_each_cameras_rays_bit_for_bit_and_boresights_are_level():
    cams = nominal_device().cameras
    r_b_a = fr.body_to_level(np.radians(0.3), np.radians(-0.2))
    met = Met(5.0, 950.0, 40.0)
    cents = [_centroids(cams[0], 7), _centroids(cams[1], 0), _centroids(cams[2], 4)]
    level = level_rays(cams, cents, r_b_a, met, "refco")
    assert [len(v) for v in level] == [7, 0, 4]
    for cam, c, v in zip(cams, cents, level):
        if len(c.u):
            # one refraction pass for all cameras gives what camera by camera gives
            assert np.array_equal(v, remove_refraction(cam.unproject_body(c.u, c.v) @ r_b_a.T, met, "refco"))
    bores = boresights_level(cams, level, r_b_a)
    assert bores.shape == (3, 3)
    assert np.array_equal(bores[0], fr.unit(level[0].mean(axis=0)))
    # a camera that saw nothing: its body boresight turned into the level frame by the tilt
    assert np.allclose(bores[1], r_b_a @ cams[1].boresight_body, atol=1e-15)
    # each mean ray lies within its camera's field of the level boresight
    for k in (0, 2):
        assert fr.angle_between(bores[k], r_b_a @ cams[k].boresight_body) < cams[k].half_diagonal_rad
