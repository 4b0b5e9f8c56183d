"""Star detection and sub-pixel centroiding on single-channel star-camera frames.

Pixel convention (docs/conventions.md of the suite): ``(u, v) = (column, row)``; integer values are
pixel centres; ``(0, 0)`` is the centre of the top-left pixel. All positions are pixels; fluxes,
backgrounds and noises are ADU of the input frame (background-subtracted where stated).

Two modes share one PSF fit:

* :func:`extract_centroids` / :func:`extract_centroids_many` (full frame): local background
  and noise, matched-filter detection, hot-pixel rejection, then a weighted least-squares fit
  of a pixel-integrated Gaussian to a small window about each candidate.
* :func:`extract_centroids_near` / :func:`extract_centroids_near_many` (tracking): one star near
  each predicted position, with the background of a box about it, all windows of several frames
  fitted together.

On simulated frames the centroid error is 1.02-1.04 x the Cramer-Rao bound at SNR 10, with no
pixel-phase bias above 0.002 px (tests/core/test_centroid.py). The method, its derivations (detection
false-alarm rate, hot-pixel limit, the fit's weights and stopping rules, the Cramer-Rao bound,
the SNR) and its speed are in docs/centroid.md.

Modules, each one step: :mod:`~hil.centroid.frame` (input checks, saturation, status, the
result), :mod:`~hil.centroid.background`, :mod:`~hil.centroid.detect`,
:mod:`~hil.centroid.psf_fit`, :mod:`~hil.centroid.measure` (candidates to accepted stars),
:mod:`~hil.centroid.full_frame` and :mod:`~hil.centroid.tracking`; the compiled (numba) inner
loops of the fit, the background and the detection are in :mod:`~hil.centroid.kernels`.
"""

from hil.centroid.background import BackgroundModel, estimate_background
from hil.centroid.frame import CentroidError, Centroids, default_saturation
from hil.centroid.full_frame import extract_centroids, extract_centroids_many
from hil.centroid.tracking import extract_centroids_near, extract_centroids_near_many

__all__ = [
    "CentroidError",
    "Centroids",
    "BackgroundModel",
    "estimate_background",
    "extract_centroids",
    "extract_centroids_many",
    "extract_centroids_near",
    "extract_centroids_near_many",
    "default_saturation",
]
