"""The front of the identification pipeline, shared by the solver and the calibration fit.

Both turn a sample's centroids into level-frame directions the same way (docs/conventions.md):
unproject through the camera model and the mount (eqs. 2-3), rotate by the tilt ``R_B^a``
(eq. 4), remove the refraction along the vertical; and both hand lost-in-space identification
each camera's boresight in the level frame, where :func:`hil.identify.identify_lost_in_space`
checks the stars against it.

The same chain run forward predicts where a catalogue star falls: :func:`observed_level` (apparent
direction -> level frame, refraction added) then :func:`predict_pixels` (level -> body -> camera ->
pixel). The solver's tracking windows, the calibration's match by prediction and the recording's
predicted pixels all go this way.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from hil import frames as fr
from hil.refraction import Met, apply_refraction, remove_refraction


def level_rays(cameras: Sequence, centroids: Sequence, r_b_a: np.ndarray, met: Met,
               refraction_model: str) -> list[np.ndarray]:
    """Per camera, the unit level-frame directions (n_i, 3) of its centroids (``.u``, ``.v``)
    with the refraction removed. One refraction pass for all cameras (elementwise, so the same
    as camera by camera)."""
    rays = [cam.unproject_body(c.u, c.v) @ r_b_a.T if len(c) else np.zeros((0, 3))
            for cam, c in zip(cameras, centroids)]
    level = remove_refraction(np.concatenate(rays), met, refraction_model)
    ends = np.cumsum([len(r) for r in rays])
    return np.split(level, ends[:-1])


def boresights_level(cameras: Sequence, obs_level: Sequence[np.ndarray], r_b_a: np.ndarray) -> np.ndarray:
    """(C, 3) boresights in the level frame for lost-in-space identification: the mean of each
    camera's rays (it bounds the field; the exact boresight is not needed), or the camera's
    body boresight turned by the tilt ``r_b_a`` when it saw nothing."""
    return np.array([fr.unit(v.mean(axis=0)) if len(v) else r_b_a @ cam.boresight_body
                     for cam, v in zip(cameras, obs_level)])


def observed_level(v_apparent: np.ndarray, r_ref_level: np.ndarray, met: Met, refraction_model: str) -> np.ndarray:
    """Observed level-frame unit directions (N, 3) of apparent directions ``v_apparent`` (N, 3)
    given in a reference frame (the ITRS, or the ENU frame): rotated by ``r_ref_level`` (the
    attitude ``R_ITRS^a``, eqs. 7-8, or the identity on ENU), then refraction added along the
    vertical with the weather ``met``. The inverse of :func:`level_rays`' last step."""
    return apply_refraction(np.asarray(v_apparent) @ np.asarray(r_ref_level).T, met, refraction_model)


def predict_pixels(cam, v_level: np.ndarray, r_b_a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels ``(u, v, front)`` in camera ``cam`` of observed level-frame directions ``v_level``
    (N, 3), e.g. from :func:`observed_level`: into the body frame by the tilt (``v_B = R_a^B v_a``,
    eq. 4, ``r_b_a`` the matrix ``R_B^a``), then the mount and the lens
    (:meth:`hil.camera.Camera.project_body`, eqs. 2-3). ``front`` is False for directions
    behind the camera. The inverse of :func:`level_rays` for one camera."""
    return cam.project_body(np.atleast_2d(v_level) @ r_b_a)
