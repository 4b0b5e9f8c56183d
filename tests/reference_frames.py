"""Rotations written again from docs/conventions.md for the tests, independently of hil.frames, so
that a test of the twin's geometry does not check the suite's code against itself."""

import math

import numpy as np


def rz(t):
    """Frame rotation about z by ``t`` radians."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def enu_rows(lat, lon):
    """R_ITRS^ENU, rows E, N, U (docs/conventions.md)."""
    sp, cp, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def body_to_level(rho, tau):
    """R_B^a from the tilt (docs/conventions.md 'Tilt')."""
    xb = np.array([math.cos(rho), 0.0, math.sin(rho)])
    st = math.sin(tau)
    yb = np.array([-st * math.tan(rho), math.sqrt(1 - st * st - (st * math.tan(rho)) ** 2), st])
    return np.column_stack([xb, yb, np.cross(xb, yb)])
