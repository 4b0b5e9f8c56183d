"""The front of the identification pipeline, shared by the solver and the calibration fit.

Both turn a sample's centroids into level-frame directions the same way (docs/conventions.md):
unproject through the camera model and the mount (eqs. 2-3), rotate by the tilt ``R_B^a``
(eq. 4), remove the refraction along the vertical; and both hand lost-in-space identification
each camera's boresight in the level frame, where :func:`hil.identify.identify_lost_in_space`
checks the stars against it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from hil import frames as fr
from hil.refraction import Met, remove_refraction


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
