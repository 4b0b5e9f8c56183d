"""Image formation for the digital twin: one 16-bit single-channel star-camera frame.

Given where each star lands on the detector (pixel ``(u, v)``, docs/conventions.md: ``u`` column,
``v`` row, integer = pixel centre, ``(0, 0)`` = centre of the top-left pixel) and how many
photo-electrons it delivers in the exposure, :func:`render_frame` makes the frame a camera would
read out, and :func:`expected_electrons` the noiseless expectation of the same frame. Where the
stars land (projection, distortion, refraction) is decided elsewhere.

Signal chain of one pixel (all in electrons until the ADC)
----------------------------------------------------------
    lambda = t * (sky(u, v) * T_sky(u, v) + dark + hot)  +  sum_stars  F_s * T(u_s, v_s) * P_s(pixel)
    K      = Poisson(lambda)  [+ cosmic-ray charge]       (shot noise, exact)
    K'     = min(K, full_well)                            (charge saturation)
    e      = K' + read_noise * N(0, 1)                    (read noise)
    n      = clip(Q(e / gain + bias), 0, 2^bits - 1)      (ADC; Q = round or floor)
    word   = n * 2^(16 - bits)   (12-bit data stored in 16-bit words as multiples of 16; the
             saturated code 4095 reads 0xFFFF = 65535 like the FLIR Blackfly S frames in
             the ESA tetra3 set the tests read (tests/shared_data.py), unless
             ``SensorModel.saturated_word_max`` is False)

``gain_e_per_adu`` and ``bias_adu`` are in counts of the ADC itself (native 12-bit counts for a
12-bit sensor), not of the stored 16-bit word. ``P_s`` is the *pixel-integrated* PSF (fraction of
the star's electrons falling in the pixel), ``T`` a cloud's transmission.

Quantisation: ``"round"`` (default) gives ``n = floor(e / gain + bias + 1/2)``: unbiased, with a
variance of ``gain^2 / 12`` e-^2 added (Sheppard) once the noise is more than ~0.5 ADU;
``"floor"`` (an ADC that truncates) gives ``n = floor(e / gain + bias)``: the same variance, but a
mean 0.5 ADU low. :func:`adu_to_electrons` undoes either.

Sampling (exact, fast)
----------------------
Full-frame ``Generator.poisson`` costs ~40 ms per 1024x768 frame here, ``standard_normal`` ~10 ms.
With a uniform sky every background pixel has the *same* discrete distribution of its output
word: ``P(n) = sum_k Pois(k; lambda) P(Q((min(k, FW) + r Z) / g + b) = n)``. That distribution is
tabulated once (cumulative probabilities to double precision, cached) and each pixel is drawn by
inverting it with one 64-bit uniform (``Generator.integers``): a 65536-entry guide table indexed by
the top 16 bits settles all pixels but a fraction (possible words - 1) / 65536 (0.02 % at the
defaults), which are settled by a binary search on the full 64 bits. The pixels under star stamps, hot pixels and cosmic-ray hits are then drawn again,
explicitly (``Generator.poisson`` + ``standard_normal``), and replace the background draw; the
pixels being independent, the frame is an exact draw of the model above (probabilities to
~2^-53). A sky gradient or a cloud that dims the sky makes the background non-uniform: then every
pixel takes the explicit path (exact, ~45-60 ms a frame here).

Zero point (``DEFAULT_ZERO_POINT_E_PER_S``)
--------------------------------------------
Design target: a magnitude-7 star reaches SNR ~10 in 0.1-0.2 s with a 60 mm f/2 lens,
1-2 e- read noise and a dark sky. SNR is taken in the suite's own convention (hil/centroid/, the
``snr`` it reports): ``SNR = F / sqrt(F + 4 pi s^2 V)``, ``F`` the star's electrons, ``s`` the PSF
sigma (1 px by default), ``V = t (sky + dark) + read^2 + gain^2 / 12`` the background variance
per pixel in e-^2. With the defaults (t = 0.15 s, read 1.5 e-, gain 1 e-/ADU, dark 1 e-/s, sky
0.53 e-/px/s): ``V = 0.15 + 0.08 + 2.25 + 0.083 = 2.56``; ``4 pi V = 32.2``; SNR = 10 needs
``F^2 = 100 (F + 32.2)``, ``F = 50 + sqrt(2500 + 3220) = 125.6 e-``; and ``ZP = F / (10^-2.8 t)
= 125.6 / (1.585e-3 * 0.15) = 5.3e5 e-/s``. Photon budget for comparison: a V = 0 star gives
~8.8e5 photons s^-1 cm^-2 in V (3.63e-9 erg s^-1 cm^-2 A^-1 * 880 A / (hc / 550 nm)); a 60.58 mm
f/2 lens has a 30.3 mm pupil, 7.2 cm^2, so 6.3e6 photons/s; the zero point above is an
end-to-end efficiency of 0.084 (ideal: optics 0.85 x atmosphere at 45 deg, airmass 1.41 at
0.2 mag/airmass, 0.77 x QE 0.45 = 0.29; the factor 3.5 = 1.4 mag left for interline-CCD
microlens losses at f/2, vignetting, filter/band mismatch and haze). With the ideal 0.29 a mag-7
star would reach SNR ~20 instead. :func:`zero_point_from_aperture` gives the budget for other
optics.

The paper (Wang et al., Acta Photonica Sinica 44(9) 0923002, 2015) gives the camera (1024 x 768, 4.65 um pixels,
4.5 x 3.375 deg field: section 3), the limiting magnitude 7 (section 3) and the centroid error at
SNR 10, N(0, 0.051 px) (section 2.1 item 4, Table 1 item 6); it has no equation for image
formation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import gammaln, ndtr, ndtri, pdtrc

from hil.errors import InputError

__all__ = [
    "RenderError",
    "SensorModel",
    "PSFModel",
    "CloudField",
    "Stamp",
    "DEFAULT_ZERO_POINT_E_PER_S",
    "DEFAULT_SKY_MAG_PER_ARCSEC2",
    "DEFAULT_PIXEL_SCALE_ARCSEC",
    "DEFAULT_SKY_E_PER_PX_S",
    "DEFAULT_EXPOSURE_S",
    "magnitude_to_electrons",
    "zero_point_from_aperture",
    "sky_electrons_per_px_s",
    "psf_stamp",
    "hot_pixel_indices",
    "sky_background",
    "expected_electrons",
    "adu_to_electrons",
    "electrons_to_words",
    "background_word_pmf",
    "snr_convention",
    "snr_box_aperture",
    "snr_optimal",
    "zero_point_for_snr",
    "render_frame",
    "benchmark_render",
]

DEFAULT_ZERO_POINT_E_PER_S = 5.3e5
"""Electrons per second from a magnitude-0 star (module docstring, 'Zero point')."""
DEFAULT_EXPOSURE_S = 0.15
"""Reference exposure of the zero-point derivation (s)."""
DEFAULT_PIXEL_SCALE_ARCSEC = 4.65e-3 / 60.58 * 180.0 / math.pi * 3600.0
"""Pixel scale of the paper's camera, 4.65 um pixels behind 60.58 mm: 15.83 arcsec/px."""
DEFAULT_SKY_MAG_PER_ARCSEC2 = 21.0
"""Dark rural sky, V mag/arcsec^2 (a pristine site is 21.6-22)."""

_PHOTONS_V0_PER_S_CM2 = 8.8e5  # V = 0 photon flux in the V band (module docstring)
_N_SIGMA_STAMP = 7.0           # stamp half-size in PSF sigmas: tail mass 2 Phi(-7) = 2.6e-12
_GL_NODES_PER_COLUMN = 12      # Gauss-Legendre nodes per column (elliptical PSF)
_TAIL_Z = 12.0                 # Poisson / read-noise tails cut at 12 sigma (mass < 1e-32)
_TWO64 = 2.0 ** 64
_MAX_U64_FLOAT = np.nextafter(_TWO64, 0.0)  # largest float64 below 2^64


class RenderError(InputError):
    """Bad input to the renderer (a model parameter, a star list or an option), with the reason."""


# --------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SensorModel:
    """Detector and read-out chain (module docstring, 'Signal chain').

    width, height            pixels (columns, rows)
    bit_depth                ADC bits, 8..16; data below 16 bits are stored MSB-aligned in
                             uint16 words (a 12-bit code n is stored as 16 n)
    gain_e_per_adu           electrons per ADC count (native counts of ``bit_depth`` bits)
    read_noise_e             read noise, electrons rms (>= 0)
    bias_adu                 offset added by the ADC, native counts (>= 0)
    dark_current_e_per_s     dark current of a normal pixel, e-/px/s
    full_well_e              charge a pixel holds before it saturates, electrons (floored)
    hot_pixel_fraction       fraction of pixels that are hot (fixed positions, see seed)
    hot_pixel_rate_e_per_s   extra dark current of a hot pixel, e-/s (added to the dark current)
    quantisation             "round" or "floor" (module docstring)
    seed                     seed of the sensor's fixed pattern (hot-pixel positions); the frame's
                             random generator does not move them
    saturated_word_max       a saturated code (2^bits - 1) reads 65535 in the stored word (FLIR
                             behaviour) instead of (2^bits - 1) * 2^(16 - bits)

    Defaults: the paper's 1024 x 768 detector with a modern 12-bit CMOS read-out at high gain
    (the ADC saturates at 4031 e- above bias, before the full well).
    """

    width: int = 1024
    height: int = 768
    bit_depth: int = 12
    gain_e_per_adu: float = 1.0
    read_noise_e: float = 1.5
    bias_adu: float = 64.0
    dark_current_e_per_s: float = 1.0
    full_well_e: float = 10500.0
    hot_pixel_fraction: float = 2e-4
    hot_pixel_rate_e_per_s: float = 500.0
    quantisation: str = "round"
    seed: int = 0
    saturated_word_max: bool = True

    def __post_init__(self):
        for name in ("width", "height", "bit_depth", "seed"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
                raise RenderError(f"SensorModel.{name} must be an integer, got {val!r}")
        if self.width < 1 or self.height < 1:
            raise RenderError(f"SensorModel size must be positive, got {self.width} x {self.height}")
        if not 8 <= self.bit_depth <= 16:
            raise RenderError(f"SensorModel.bit_depth must be 8..16 (12 or 16 typical), got "
                              f"{self.bit_depth}")
        _require(self.gain_e_per_adu > 0, f"SensorModel.gain_e_per_adu must be > 0, got "
                 f"{self.gain_e_per_adu}")
        for name in ("read_noise_e", "bias_adu", "dark_current_e_per_s", "hot_pixel_rate_e_per_s"):
            val = getattr(self, name)
            _require(np.isfinite(val) and val >= 0, f"SensorModel.{name} must be finite and >= 0,"
                     f" got {val}")
        _require(np.isfinite(self.full_well_e) and self.full_well_e >= 1,
                 f"SensorModel.full_well_e must be finite and >= 1, got {self.full_well_e}")
        _require(0 <= self.hot_pixel_fraction <= 1, f"SensorModel.hot_pixel_fraction must be in "
                 f"[0, 1], got {self.hot_pixel_fraction}")
        _require(self.quantisation in ("round", "floor"), f"SensorModel.quantisation must be "
                 f"'round' or 'floor', got {self.quantisation!r}")
        _require(self.bias_adu <= self.adc_max, f"SensorModel.bias_adu {self.bias_adu} is above "
                 f"the ADC maximum {self.adc_max}")

    @property
    def adc_max(self) -> int:
        """Largest native ADC code, 2^bit_depth - 1."""
        return (1 << self.bit_depth) - 1

    @property
    def word_scale(self) -> int:
        """Stored word per native code, 2^(16 - bit_depth) (16 for 12-bit data)."""
        return 1 << (16 - self.bit_depth)

    @property
    def full_well_int(self) -> int:
        """Full well as a whole number of electrons."""
        return int(math.floor(self.full_well_e))

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape (rows, columns)."""
        return (self.height, self.width)


@dataclass(frozen=True)
class PSFModel:
    """Point-spread function, always integrated over each pixel (a 1 x 1 px square).

    kind = "gaussian":   circular Gaussian, ``sigma_px``.
    kind = "elliptical": Gaussian with sigmas ``sigma_major_px`` >= ``sigma_minor_px`` along its
                         axes; the major axis points at ``angle_deg`` from +u (columns) towards +v
                         (rows, down the image).
    kind = "defocus":    uniform disk of radius ``radius_px`` convolved with a Gaussian of
                         ``sigma_px`` (> 0, the 'small Gaussian' of diffraction and seeing).
    All lengths in pixels. Use the constructors :meth:`gaussian`, :meth:`elliptical`,
    :meth:`defocus`.
    """

    kind: str = "gaussian"
    sigma_px: float = 1.0
    sigma_major_px: float = 0.0
    sigma_minor_px: float = 0.0
    angle_deg: float = 0.0
    radius_px: float = 0.0

    def __post_init__(self):
        if self.kind == "gaussian":
            _require(_finite_pos(self.sigma_px, 0.05), f"gaussian PSF needs sigma_px >= 0.05 px, "
                     f"got {self.sigma_px}")
        elif self.kind == "elliptical":
            _require(_finite_pos(self.sigma_minor_px, 0.05) and _finite_pos(self.sigma_major_px, 0.05),
                     f"elliptical PSF needs sigma_major_px, sigma_minor_px >= 0.05 px, got "
                     f"{self.sigma_major_px}, {self.sigma_minor_px}")
            _require(self.sigma_major_px >= self.sigma_minor_px, f"elliptical PSF: sigma_major_px "
                     f"{self.sigma_major_px} < sigma_minor_px {self.sigma_minor_px}")
            _require(np.isfinite(self.angle_deg), f"elliptical PSF: angle_deg must be finite, got "
                     f"{self.angle_deg}")
        elif self.kind == "defocus":
            _require(_finite_pos(self.radius_px, 0.0) and self.radius_px <= 50,
                     f"defocus PSF needs 0 < radius_px <= 50, got {self.radius_px}")
            _require(_finite_pos(self.sigma_px, 0.05), f"defocus PSF needs a blur sigma_px >= "
                     f"0.05 px, got {self.sigma_px}")
        else:
            raise RenderError(f"PSFModel.kind must be 'gaussian', 'elliptical' or 'defocus', got "
                              f"{self.kind!r}")

    @classmethod
    def gaussian(cls, sigma_px: float) -> "PSFModel":
        """Circular Gaussian PSF of sigma ``sigma_px`` (pixels)."""
        return cls(kind="gaussian", sigma_px=sigma_px)

    @classmethod
    def elliptical(cls, sigma_major_px: float, sigma_minor_px: float, angle_deg: float) -> "PSFModel":
        """Elliptical Gaussian; major axis at ``angle_deg`` from +u towards +v (pixels, degrees)."""
        return cls(kind="elliptical", sigma_major_px=sigma_major_px, sigma_minor_px=sigma_minor_px,
                   angle_deg=angle_deg)

    @classmethod
    def defocus(cls, radius_px: float, sigma_px: float = 0.5) -> "PSFModel":
        """Uniform disk of ``radius_px`` convolved with a Gaussian of ``sigma_px`` (pixels)."""
        return cls(kind="defocus", radius_px=radius_px, sigma_px=sigma_px)

    def covariance(self) -> np.ndarray:
        """2x2 covariance of the PSF in (u, v), px^2 (a disk of radius r adds r^2 / 4 per axis)."""
        if self.kind == "elliptical":
            a = math.radians(self.angle_deg)
            rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            return rot @ np.diag([self.sigma_major_px ** 2, self.sigma_minor_px ** 2]) @ rot.T
        extra = self.radius_px ** 2 / 4.0 if self.kind == "defocus" else 0.0
        return np.eye(2) * (self.sigma_px ** 2 + extra)


@dataclass(frozen=True, eq=False)
class CloudField:
    """Cloud transmission over the frame: ``transmission`` (height, width) in [0, 1], 1 = clear.

    A star at (u, v) is dimmed by the transmission there (bilinear): the cloud is far out of
    focus, so it dims a star's whole image alike. With ``dims_sky`` the sky background behind
    the cloud is dimmed by the same factor per pixel (a dark cloud against airglow; dark current
    is not dimmed); set it False for a cloud as bright as the sky it hides.
    """

    transmission: np.ndarray
    dims_sky: bool = True

    def __post_init__(self):
        t = np.asarray(self.transmission, dtype=np.float64)
        _require(t.ndim == 2, f"CloudField.transmission must be 2-D (height, width), got shape "
                 f"{t.shape}")
        _require(bool(np.all(np.isfinite(t))) and t.min() >= 0 and t.max() <= 1,
                 "CloudField.transmission must be finite and within [0, 1]")
        object.__setattr__(self, "transmission", t)

    @classmethod
    def edge(cls, width: int, height: int, *, angle_deg: float = 0.0, offset_px: float = 0.0,
             depth: float = 0.8, softness_px: float = 40.0, dims_sky: bool = True) -> "CloudField":
        """A cloud bank with a soft straight edge.

        The edge passes ``offset_px`` from the image centre along the unit normal
        ``n = (cos a, sin a)`` (a = ``angle_deg`` from +u towards +v); the cloud lies on the +n
        side. Transmission ``1 - depth * (1 + tanh(d / softness_px)) / 2``, ``d`` the signed
        distance from the edge (pixels).
        """
        _require(0 <= depth <= 1, f"cloud depth must be in [0, 1], got {depth}")
        _require(softness_px > 0, f"cloud softness_px must be > 0, got {softness_px}")
        a = math.radians(angle_deg)
        vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
        d = ((uu - (width - 1) / 2) * math.cos(a) + (vv - (height - 1) / 2) * math.sin(a)
             - offset_px)
        return cls(1.0 - depth * 0.5 * (1.0 + np.tanh(d / softness_px)), dims_sky=dims_sky)

    def at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Transmission at pixel positions (u, v), bilinear, held constant beyond the edges."""
        t = self.transmission
        h, w = t.shape
        x = np.clip(np.asarray(u, np.float64), 0, w - 1)
        y = np.clip(np.asarray(v, np.float64), 0, h - 1)
        x0 = np.minimum(np.floor(x).astype(np.intp), w - 1)
        y0 = np.minimum(np.floor(y).astype(np.intp), h - 1)
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        fx, fy = x - x0, y - y0
        top = t[y0, x0] * (1 - fx) + t[y0, x1] * fx
        bot = t[y1, x0] * (1 - fx) + t[y1, x1] * fx
        return top * (1 - fy) + bot * fy


@dataclass(frozen=True)
class Stamp:
    """A PSF rendered on a small pixel window: ``values[i, j]`` is the fraction of the star's
    electrons in pixel (row ``row0 + i``, column ``col0 + j``)."""

    row0: int
    col0: int
    values: np.ndarray


def _require(ok: bool, message: str) -> None:
    """Raise :class:`RenderError` with ``message`` unless ``ok``."""
    if not ok:
        raise RenderError(message)


def _finite_pos(x, minimum: float) -> bool:
    """True if ``x`` is a finite number > 0 and >= ``minimum``."""
    try:
        xf = float(x)
    except (TypeError, ValueError):
        return False
    return math.isfinite(xf) and xf > 0 and xf >= minimum


# --------------------------------------------------------------------------------------------
# Photometry
# --------------------------------------------------------------------------------------------

def magnitude_to_electrons(mag, exposure_s: float,
                           zero_point_e_per_s: float = DEFAULT_ZERO_POINT_E_PER_S) -> np.ndarray:
    """Photo-electrons of a star of magnitude ``mag`` in ``exposure_s`` seconds.

    ``F = ZP * 10^(-0.4 mag) * t``, ZP in e-/s for magnitude 0 (module docstring, 'Zero point').
    """
    m = np.asarray(mag, dtype=np.float64)
    _require(bool(np.all(np.isfinite(m))), "magnitudes must be finite")
    _require(math.isfinite(exposure_s) and exposure_s > 0, f"exposure_s must be > 0, got {exposure_s}")
    _require(math.isfinite(zero_point_e_per_s) and zero_point_e_per_s > 0,
             f"zero_point_e_per_s must be > 0, got {zero_point_e_per_s}")
    return zero_point_e_per_s * 10.0 ** (-0.4 * m) * exposure_s


def zero_point_from_aperture(aperture_diameter_mm: float, throughput: float) -> float:
    """Photon-budget zero point (e-/s for V = 0): 8.8e5 photons s^-1 cm^-2 x pupil area x
    end-to-end efficiency ``throughput`` (optics x atmosphere x QE), pupil diameter in mm."""
    _require(aperture_diameter_mm > 0, f"aperture_diameter_mm must be > 0, got {aperture_diameter_mm}")
    _require(0 < throughput <= 1, f"throughput must be in (0, 1], got {throughput}")
    area_cm2 = math.pi * (aperture_diameter_mm / 20.0) ** 2
    return _PHOTONS_V0_PER_S_CM2 * area_cm2 * throughput


def sky_electrons_per_px_s(mag_per_arcsec2: float = DEFAULT_SKY_MAG_PER_ARCSEC2,
                           pixel_scale_arcsec: float = DEFAULT_PIXEL_SCALE_ARCSEC,
                           zero_point_e_per_s: float = DEFAULT_ZERO_POINT_E_PER_S) -> float:
    """Sky background in e-/px/s from a surface brightness in mag/arcsec^2:
    ``ZP * 10^(-0.4 mu) * scale^2`` (scale in arcsec/px)."""
    _require(pixel_scale_arcsec > 0, f"pixel_scale_arcsec must be > 0, got {pixel_scale_arcsec}")
    return zero_point_e_per_s * 10.0 ** (-0.4 * mag_per_arcsec2) * pixel_scale_arcsec ** 2


DEFAULT_SKY_E_PER_PX_S = sky_electrons_per_px_s()
"""Sky of 21.0 mag/arcsec^2 on 15.83 arcsec pixels at the default zero point: 0.53 e-/px/s."""


def _noise_var_per_px(sensor: SensorModel, exposure_s: float, sky_e_per_px_s: float) -> float:
    """Background variance per pixel, e-^2: t (sky + dark) + read^2 + gain^2 / 12."""
    return (exposure_s * (sky_e_per_px_s + sensor.dark_current_e_per_s)
            + sensor.read_noise_e ** 2 + sensor.gain_e_per_adu ** 2 / 12.0)


def snr_convention(electrons, sensor: SensorModel, psf: PSFModel, exposure_s: float,
                   sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S) -> np.ndarray:
    """The suite's SNR (hil/centroid/): ``F / sqrt(F + 4 pi s^2 V)``, electrons.

    ``s^2`` is the PSF's mean variance per axis (trace / 2 of :meth:`PSFModel.covariance`),
    ``V`` the background variance per pixel (t (sky + dark) + read^2 + gain^2 / 12, e-^2). In the
    background-limited limit of a well-sampled Gaussian this is the SNR of the optimal
    (PSF-weighted) flux estimate; otherwise an approximation of it (:func:`snr_optimal`).
    """
    f = np.asarray(electrons, np.float64)
    s2 = float(np.trace(psf.covariance())) / 2.0
    return f / np.sqrt(f + 4.0 * math.pi * s2 * _noise_var_per_px(sensor, exposure_s, sky_e_per_px_s))


def snr_box_aperture(electrons: float, u: float, v: float, half_width: int, sensor: SensorModel,
                     psf: PSFModel, exposure_s: float,
                     sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S) -> float:
    """SNR of the plain sum of a (2h+1)^2 box centred on pixel (round(u), round(v)), minus the
    known background: ``S / sqrt(S + n V)``, ``S = F * (PSF fraction in the box)``, n = (2h+1)^2,
    V as in :func:`snr_convention` (exact for this estimator while quantisation noise is
    ``gain^2 / 12``, i.e. the noise is >~ 0.5 ADU, and no pixel saturates)."""
    frac = _box_fraction(psf, u, v, half_width)
    s = electrons * frac
    n = (2 * half_width + 1) ** 2
    return s / math.sqrt(s + n * _noise_var_per_px(sensor, exposure_s, sky_e_per_px_s))


def snr_optimal(electrons: float, u: float, v: float, sensor: SensorModel, psf: PSFModel,
                exposure_s: float, sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S) -> float:
    """SNR of the minimum-variance linear flux estimate at a known position and PSF:
    ``F sqrt(sum_k P_k^2 / (F P_k + V))`` over the stamp's pixels (P_k pixel fractions), i.e.
    the estimator ``F_hat = sum_k w_k (x_k - B) / sum_k w_k P_k`` with ``w_k = P_k / (F P_k + V)``."""
    st = psf_stamp(psf, u, v)
    p = st.values.ravel()
    var = electrons * p + _noise_var_per_px(sensor, exposure_s, sky_e_per_px_s)
    return float(electrons * math.sqrt(np.sum(p * p / var)))


def zero_point_for_snr(target_snr: float = 10.0, mag: float = 7.0,
                       exposure_s: float = DEFAULT_EXPOSURE_S, sensor: SensorModel | None = None,
                       psf: PSFModel | None = None,
                       sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S) -> float:
    """Zero point (e-/s at mag 0) at which a star of ``mag`` reaches ``target_snr`` in
    :func:`snr_convention`: ``F = S^2/2 + sqrt(S^4/4 + S^2 4 pi s^2 V)``, ``ZP = F / (10^(-0.4 m) t)``."""
    sensor = SensorModel() if sensor is None else sensor
    psf = PSFModel() if psf is None else psf
    _require(target_snr > 0, f"target_snr must be > 0, got {target_snr}")
    s2 = float(np.trace(psf.covariance())) / 2.0
    nv = 4.0 * math.pi * s2 * _noise_var_per_px(sensor, exposure_s, sky_e_per_px_s)
    q = target_snr ** 2
    flux = q / 2.0 + math.sqrt(q * q / 4.0 + q * nv)
    return flux / (10.0 ** (-0.4 * mag) * exposure_s)


# --------------------------------------------------------------------------------------------
# PSF stamps (pixel-integrated)
# --------------------------------------------------------------------------------------------

def _bin_probs(edges: np.ndarray) -> np.ndarray:
    """P(edges[i] < Z < edges[i+1]) for a standard normal Z along the last axis, accurate in
    both tails (upper-tail differences where the bin lies above 0)."""
    lo_tail = ndtr(edges)
    hi_tail = ndtr(-edges)
    above = edges[..., :-1] > 0
    return np.where(above, hi_tail[..., :-1] - hi_tail[..., 1:], lo_tail[..., 1:] - lo_tail[..., :-1])


def _index_range(centre: float, half_extent: float) -> np.ndarray:
    """Integer pixel indices covering ``centre +- half_extent`` (pixels)."""
    return np.arange(math.floor(centre - half_extent), math.ceil(centre + half_extent) + 1)


def _gaussian_profile(idx: np.ndarray, centre: float, sigma: float) -> np.ndarray:
    """Fraction of a 1-D Gaussian N(centre, sigma^2) in each pixel idx (spanning idx +- 1/2)."""
    edges = (np.append(idx - 0.5, idx[-1] + 0.5) - centre) / sigma
    return _bin_probs(edges)


def _gaussian_stamp(psf: PSFModel, u: float, v: float) -> Stamp:
    """Pixel-integrated circular Gaussian: outer product of erf differences (exact)."""
    s = psf.sigma_px
    ext = _N_SIGMA_STAMP * s + 1.0
    cols, rows = _index_range(u, ext), _index_range(v, ext)
    vals = np.outer(_gaussian_profile(rows, v, s), _gaussian_profile(cols, u, s))
    return Stamp(int(rows[0]), int(cols[0]), vals)


@lru_cache(maxsize=8)
def _gauss_legendre01(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1] (weights sum to 1)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1.0) / 2.0, w / 2.0


def _elliptical_stamp(psf: PSFModel, u: float, v: float) -> Stamp:
    """Pixel-integrated elliptical Gaussian.

    The density is the u-marginal N(u, su^2) times the conditional v | u' ~ N(v + k (u' - u),
    s_c^2), k = C_uv / C_uu, s_c^2 = det C / C_uu. Over a row the conditional integrates exactly
    (erf differences); over a column the remaining 1-D integral is taken by Gauss-Legendre
    quadrature in the marginal's cumulative probability q (so the column masses, and the total
    flux, are exact erf differences; nodes ``u' = u + su Phi^-1(q)``, upper-tail form to the
    right of the centre for accuracy).
    """
    cov = psf.covariance()
    su = math.sqrt(cov[0, 0])
    slope = cov[0, 1] / cov[0, 0]
    sc = math.sqrt(max(cov[1, 1] - cov[0, 1] ** 2 / cov[0, 0], 0.0))
    ext_u = _N_SIGMA_STAMP * su + 1.0
    ext_v = _N_SIGMA_STAMP * (abs(slope) * su + sc) + 1.0
    cols, rows = _index_range(u, ext_u), _index_range(v, ext_v)
    ea = (cols - 0.5 - u) / su          # column edges, standardised
    eb = (cols + 0.5 - u) / su
    mass = _bin_probs(np.append(ea, eb[-1]))                      # exact column masses
    x01, w01 = _gauss_legendre01(_GL_NODES_PER_COLUMN)
    right = ea > 0
    lo_a, lo_b = ndtr(ea), ndtr(eb)
    up_a, up_b = ndtr(-ea), ndtr(-eb)
    q_lo = lo_a[:, None] + (lo_b - lo_a)[:, None] * x01[None, :]
    q_up = up_b[:, None] + (up_a - up_b)[:, None] * x01[None, :]
    z = np.where(right[:, None], -ndtri(np.where(right[:, None], q_up, 0.5)),
                 ndtri(np.where(right[:, None], 0.5, q_lo)))
    mu = v + slope * su * z                                       # conditional row means
    redges = np.append(rows - 0.5, rows[-1] + 0.5)
    p_rows = _bin_probs((redges[None, None, :] - mu[..., None]) / sc)   # (ncol, nq, nrow)
    vals = np.einsum("cqr,q,c->rc", p_rows, w01, mass)
    return Stamp(int(rows[0]), int(cols[0]), vals)


@lru_cache(maxsize=32)
def _disk_nodes(radius: float, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadrature of the uniform disk of ``radius``: points (x, y) and weights summing to 1.

    Area-uniform polar rule: Gauss-Legendre in xi = (rho / r)^2 on [0, 1] times the periodic
    trapezoid rule in the angle. The angles are symmetric (n_theta a multiple of 4), so the
    points' centroid is the disk centre. Node counts grow with r / s_e, s_e^2 = sigma^2 + 1/12
    the scale of the pixel-integrated Gaussian each point carries, to keep the quadrature error
    far below 1e-9 of the flux per pixel.
    """
    se = math.sqrt(sigma ** 2 + 1.0 / 12.0)
    n_theta = 4 * math.ceil(2.5 * radius / se) + 8
    n_r = math.ceil(3.0 * radius / se) + 6
    xi, wr = _gauss_legendre01(n_r)
    theta = 2.0 * math.pi * (np.arange(n_theta) + 0.5) / n_theta
    rho = radius * np.sqrt(xi)
    x = (rho[:, None] * np.cos(theta)[None, :]).ravel()
    y = (rho[:, None] * np.sin(theta)[None, :]).ravel()
    w = (wr[:, None] * np.full(n_theta, 1.0 / n_theta)[None, :]).ravel()
    return x, y, w


def _defocus_stamp(psf: PSFModel, u: float, v: float) -> Stamp:
    """Pixel-integrated disk (x) Gaussian: the disk supersampled by :func:`_disk_nodes`, each
    sub-sample carrying an exactly pixel-integrated Gaussian (separable erf differences), so
    ``stamp = Gy^T diag(w) Gx``."""
    r, s = psf.radius_px, psf.sigma_px
    ext = r + _N_SIGMA_STAMP * s + 1.0
    cols, rows = _index_range(u, ext), _index_range(v, ext)
    px, py, w = _disk_nodes(r, s)
    cedges = np.append(cols - 0.5, cols[-1] + 0.5)
    redges = np.append(rows - 0.5, rows[-1] + 0.5)
    gx = _bin_probs((cedges[None, :] - (u + px)[:, None]) / s)
    gy = _bin_probs((redges[None, :] - (v + py)[:, None]) / s)
    vals = (gy * w[:, None]).T @ gx
    return Stamp(int(rows[0]), int(cols[0]), vals)


_STAMPERS = {"gaussian": _gaussian_stamp, "elliptical": _elliptical_stamp,
             "defocus": _defocus_stamp}


def psf_stamp(psf: PSFModel, u: float, v: float) -> Stamp:
    """The PSF centred at pixel position (u, v) on a window reaching 7 sigma (plus the disk
    radius, plus 1 px) from the centre; values are fractions of the star's electrons per pixel
    and sum to 1 - O(1e-11) (the Gaussian tails beyond the window)."""
    _require(math.isfinite(u) and math.isfinite(v), f"star position must be finite, got ({u}, {v})")
    return _STAMPERS[psf.kind](psf, float(u), float(v))


def _box_fraction(psf: PSFModel, u: float, v: float, half_width: int) -> float:
    """PSF fraction in the (2h+1)^2 box centred on pixel (round(u), round(v))."""
    _require(int(half_width) == half_width and half_width >= 0,
             f"half_width must be a non-negative integer, got {half_width}")
    st = psf_stamp(psf, u, v)
    r0, c0 = int(round(v)) - half_width - st.row0, int(round(u)) - half_width - st.col0
    n = 2 * half_width + 1
    _require(r0 >= 0 and c0 >= 0 and r0 + n <= st.values.shape[0] and c0 + n <= st.values.shape[1],
             f"box of half-width {half_width} is larger than the PSF stamp")
    return float(st.values[r0:r0 + n, c0:c0 + n].sum())


# --------------------------------------------------------------------------------------------
# Expectation image
# --------------------------------------------------------------------------------------------

@lru_cache(maxsize=16)
def hot_pixel_indices(sensor: SensorModel) -> np.ndarray:
    """Flat indices (row * width + column) of the hot pixels, sorted: ``round(fraction * W * H)``
    distinct positions drawn with ``numpy.random.default_rng(sensor.seed)`` (the sensor's fixed
    pattern, independent of any frame's generator). Read-only array."""
    npx = sensor.width * sensor.height
    n_hot = int(round(sensor.hot_pixel_fraction * npx))
    idx = np.sort(np.random.default_rng(sensor.seed).choice(npx, size=n_hot, replace=False))
    idx.setflags(write=False)
    return idx


def _check_gradient(gradient) -> tuple[float, float] | None:
    """Validate an optional sky gradient (g_u, g_v), e-/px/s per pixel."""
    if gradient is None:
        return None
    g = np.asarray(gradient, dtype=np.float64)
    _require(g.shape == (2,) and bool(np.all(np.isfinite(g))),
             f"gradient must be two finite numbers (g_u, g_v) in e-/px/s per pixel, got {gradient!r}")
    return float(g[0]), float(g[1])


def _check_cloud(cloud, sensor: SensorModel) -> CloudField | None:
    """Validate an optional cloud against the frame size."""
    if cloud is None:
        return None
    _require(isinstance(cloud, CloudField), f"cloud must be a CloudField, got {type(cloud).__name__}")
    _require(cloud.transmission.shape == sensor.shape, f"cloud transmission shape "
             f"{cloud.transmission.shape} != frame shape {sensor.shape} (rows, columns)")
    return cloud


def sky_background(sensor: SensorModel, sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S,
                   gradient=None, cloud: CloudField | None = None) -> np.ndarray | float:
    """Sky rate per pixel, e-/px/s: ``sky + g_u (u - c_u) + g_v (v - c_v)`` (c = image centre),
    times the cloud transmission when ``cloud.dims_sky``. A float when uniform, else (H, W).
    Raises if the sky would be negative anywhere (the gradient is linear: checked at corners)."""
    _require(math.isfinite(sky_e_per_px_s) and sky_e_per_px_s >= 0,
             f"sky_e_per_px_s must be finite and >= 0, got {sky_e_per_px_s}")
    g = _check_gradient(gradient)
    cloud = _check_cloud(cloud, sensor)
    cu, cv = (sensor.width - 1) / 2.0, (sensor.height - 1) / 2.0
    if g is not None and g != (0.0, 0.0):
        lowest = sky_e_per_px_s - abs(g[0]) * cu - abs(g[1]) * cv
        _require(lowest >= 0, f"sky gradient {g} makes the sky negative ({lowest:.4g} e-/px/s) "
                 f"at a corner of the frame")
        uu = (np.arange(sensor.width) - cu) * g[0]
        vv = (np.arange(sensor.height) - cv) * g[1]
        sky = np.maximum(sky_e_per_px_s + vv[:, None] + uu[None, :], 0.0)
    else:
        sky = float(sky_e_per_px_s)
    if cloud is not None and cloud.dims_sky:
        sky = sky * cloud.transmission
    return sky


def _check_stars(u, v, electrons) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Star arrays as 1-D float64 of one length; positions finite, electrons finite and >= 0."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64)).ravel()
    v = np.atleast_1d(np.asarray(v, dtype=np.float64)).ravel()
    e = np.atleast_1d(np.asarray(electrons, dtype=np.float64)).ravel()
    _require(u.shape == v.shape == e.shape, f"u, v, electrons must have one length, got "
             f"{u.size}, {v.size}, {e.size}")
    _require(bool(np.all(np.isfinite(u)) and np.all(np.isfinite(v))), "star positions must be finite")
    _require(bool(np.all(np.isfinite(e)) and np.all(e >= 0)), "star electrons must be finite and >= 0")
    return u, v, e


def _star_pixels(u, v, electrons, sensor: SensorModel, psf: PSFModel,
                 cloud: CloudField | None) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices and expected electrons of all star stamps, clipped to the frame
    (duplicates where stamps overlap; the part of a stamp off the frame is lost)."""
    if cloud is not None:
        electrons = electrons * cloud.at(u, v)
    h, w = sensor.shape
    idx_parts, val_parts = [], []
    for us, vs, es in zip(u, v, electrons):
        if es <= 0:
            continue
        st = psf_stamp(psf, us, vs)
        nr, nc = st.values.shape
        r_lo, r_hi = max(st.row0, 0), min(st.row0 + nr, h)
        c_lo, c_hi = max(st.col0, 0), min(st.col0 + nc, w)
        if r_lo >= r_hi or c_lo >= c_hi:
            continue
        vals = st.values[r_lo - st.row0:r_hi - st.row0, c_lo - st.col0:c_hi - st.col0] * es
        rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        idx_parts.append((rr * w + cc).ravel())
        val_parts.append(vals.ravel())
    if not idx_parts:
        return np.zeros(0, np.intp), np.zeros(0)
    return np.concatenate(idx_parts).astype(np.intp), np.concatenate(val_parts)


def _check_exposure(exposure_s: float) -> None:
    _require(isinstance(exposure_s, (int, float, np.floating, np.integer)) and
             math.isfinite(exposure_s) and exposure_s > 0, f"exposure_s must be > 0, got {exposure_s!r}")


def expected_electrons(u, v, electrons, sensor: SensorModel, psf: PSFModel, exposure_s: float,
                       sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S, gradient=None,
                       cloud: CloudField | None = None) -> np.ndarray:
    """Noiseless expectation of the collected charge, e- per pixel, float64 (H, W): sky (with
    gradient and cloud) + dark + hot pixels over ``exposure_s``, plus the stars' pixel-integrated
    PSFs (``electrons`` per star for this exposure, dimmed by the cloud). Before full-well and
    ADC clipping; no cosmic rays. In stored words the linear expectation is
    ``(e / gain + bias) * word_scale`` (:func:`electrons_to_words` adds the noise-free rounding)."""
    _check_exposure(exposure_s)
    u, v, electrons = _check_stars(u, v, electrons)
    lam = _background_lambda(sensor, exposure_s, sky_e_per_px_s, gradient, cloud)
    img = np.broadcast_to(lam, sensor.shape).astype(np.float64).ravel()
    hot = hot_pixel_indices(sensor)
    img[hot] += sensor.hot_pixel_rate_e_per_s * exposure_s
    idx, val = _star_pixels(u, v, electrons, sensor, psf, _check_cloud(cloud, sensor))
    np.add.at(img, idx, val)
    return img.reshape(sensor.shape)


def _background_lambda(sensor, exposure_s, sky_e_per_px_s, gradient, cloud):
    """Expected background charge per pixel, e-: t (sky + dark); float or (H, W)."""
    sky = sky_background(sensor, sky_e_per_px_s, gradient, cloud)
    return exposure_s * (sky + sensor.dark_current_e_per_s)


# --------------------------------------------------------------------------------------------
# ADC
# --------------------------------------------------------------------------------------------

def electrons_to_words(e: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Stored uint16 words for charge ``e`` (electrons, after read noise): native code
    ``clip(Q(e / gain + bias), 0, 2^bits - 1)``, times 2^(16 - bits); a saturated code reads
    65535 when ``sensor.saturated_word_max``."""
    y = np.asarray(e, dtype=np.float64) / sensor.gain_e_per_adu + sensor.bias_adu
    code = np.floor(y + 0.5) if sensor.quantisation == "round" else np.floor(y)
    code = np.clip(code, 0, sensor.adc_max).astype(np.uint32)
    return _codes_to_words(code, sensor)


def _codes_to_words(code: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Native codes (uint) to stored uint16 words (MSB-aligned; saturated code -> 65535)."""
    words = (code * sensor.word_scale).astype(np.uint16)
    if sensor.word_scale > 1 and sensor.saturated_word_max:
        words[code == sensor.adc_max] = 0xFFFF
    return words


def adu_to_electrons(frame: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Stored words back to electrons, float64: ``(code - bias + c) * gain`` with code = word //
    word_scale (65535 -> the top code), c = 0 for "round" and 1/2 for "floor" quantisation (so the
    result is unbiased for noise >~ 0.5 ADU). Clipped pixels stay clipped."""
    a = np.asarray(frame)
    _require(a.dtype == np.uint16, f"frame must be uint16, got {a.dtype}")
    code = np.minimum(a // sensor.word_scale, sensor.adc_max).astype(np.float64)
    offset = 0.5 if sensor.quantisation == "floor" else 0.0
    return (code - sensor.bias_adu + offset) * sensor.gain_e_per_adu


# --------------------------------------------------------------------------------------------
# Exact background distribution and its inverse-CDF sampler
# --------------------------------------------------------------------------------------------

def _charge_pmf(lam: float, full_well: int) -> tuple[int, np.ndarray]:
    """Poisson(lam) clipped at ``full_well`` on its support (tails beyond 12 sigma, < 1e-30,
    dropped): first k and probabilities of k, k+1, ..."""
    if lam == 0.0:
        return 0, np.ones(1)
    sd = math.sqrt(lam)
    k_lo = max(0, int(math.floor(lam - _TAIL_Z * sd - 5)))
    k_hi = int(math.ceil(lam + _TAIL_Z * sd + 30))
    if k_lo >= full_well:
        return full_well, np.ones(1)
    k_hi = min(k_hi, full_well)
    k = np.arange(k_lo, k_hi + 1, dtype=np.float64)
    p = np.exp(k * math.log(lam) - lam - gammaln(k + 1.0))
    if k_hi == full_well:                      # all charge >= full well reads full well
        p[-1] = float(pdtrc(full_well - 1, lam)) if full_well > 0 else 1.0
    return k_lo, p


def _code_thresholds(codes: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Charge e below which the unclipped native code is <= ``codes`` (electrons)."""
    half = 0.5 if sensor.quantisation == "round" else 1.0
    return (codes + half - sensor.bias_adu) * sensor.gain_e_per_adu


def _background_cdf(lam: float, sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Native codes and P(code <= c) of a background pixel of expected charge ``lam`` (e-),
    including Poisson noise, full well, read noise, quantisation and ADC clipping (codes with
    cumulative probability 0 below and 1 above the returned range are left out)."""
    k0, p = _charge_pmf(lam, sensor.full_well_int)
    r = sensor.read_noise_e
    e_lo = k0 - _TAIL_Z * r
    e_hi = k0 + p.size - 1 + _TAIL_Z * r
    half = 0.5 if sensor.quantisation == "round" else 1.0
    g, b = sensor.gain_e_per_adu, sensor.bias_adu
    c_lo = min(max(0, int(math.floor(e_lo / g + b - half)) - 1), sensor.adc_max)
    c_hi = max(min(sensor.adc_max, int(math.ceil(e_hi / g + b - half)) + 1), c_lo)
    codes = np.arange(c_lo, c_hi + 1)
    t = _code_thresholds(codes.astype(np.float64), sensor)
    fp = np.concatenate([[0.0], np.cumsum(p)])          # P(K' < k0 + j) = fp[j]
    if r == 0.0:
        j = np.clip(np.ceil(t - k0).astype(np.int64), 0, p.size)   # P(K' < t)
        cdf = fp[j]
    else:
        w = int(math.ceil(_TAIL_Z * r)) + 1
        base = np.floor(t).astype(np.int64) - w                    # k <= base: Phi ~ 1
        offs = np.arange(1, 2 * w + 2)
        kk = base[:, None] + offs[None, :]
        jj = kk - k0
        pk = np.where((jj >= 0) & (jj < p.size), p[np.clip(jj, 0, p.size - 1)], 0.0)
        below = fp[np.clip(base - k0 + 1, 0, p.size)]
        cdf = below + np.sum(pk * ndtr((t[:, None] - kk) / r), axis=1)
    cdf = np.minimum(np.maximum.accumulate(np.clip(cdf, 0.0, 1.0)), 1.0)
    if c_hi == sensor.adc_max:
        cdf[-1] = 1.0
    return codes, cdf


def background_word_pmf(lam: float, sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Exact distribution of one background pixel's stored word: (words, probabilities) for
    a pixel of expected charge ``lam`` electrons (module docstring, 'Sampling')."""
    codes, cdf = _background_cdf(float(lam), sensor)
    prob = np.diff(np.concatenate([[0.0], cdf]))
    return _codes_to_words(codes.astype(np.uint32), sensor), prob


@dataclass(frozen=True)
class _WordSampler:
    """Inverse-CDF sampler of one discrete word distribution from 64-bit uniforms."""

    thresholds: np.ndarray   # uint64, word i is drawn for thresholds[i-1] <= r < thresholds[i]
    words: np.ndarray        # uint16, one per interval (len(thresholds) + 1)
    guide: np.ndarray        # uint16 (or int32), word per top-16-bit bucket, or the sentinel
    sentinel: int

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` words drawn with ``rng``: one full-range uint64 (``Generator.integers``) per word,
        in cache-sized chunks (the stream, hence the result, does not depend on the chunking)."""
        out = np.empty(n, dtype=self.guide.dtype)
        top_max = np.iinfo(np.uint64).max
        for s in range(0, n, _CHUNK):
            raw = rng.integers(0, top_max, size=min(_CHUNK, n - s), dtype=np.uint64, endpoint=True)
            top = raw.view(np.uint16)[3::4] if _LITTLE else (raw >> np.uint64(48)).astype(np.uint16)
            part = out[s:s + raw.size]
            np.take(self.guide, top, out=part)
            amb = np.flatnonzero(part == self.sentinel)
            if amb.size:
                part[amb] = self.words[np.searchsorted(self.thresholds, raw[amb], side="right")]
        return out.astype(np.uint16, copy=False)


_LITTLE = np.little_endian
_CHUNK = 65536  # uniforms per chunk: 512 kB of uint64, stays in cache


@lru_cache(maxsize=64)
def _background_sampler(lam: float, sensor: SensorModel) -> _WordSampler:
    """Build (and cache) the guide-table sampler of a background pixel's word."""
    codes, cdf = _background_cdf(lam, sensor)
    keep = np.diff(np.concatenate([[0.0], cdf])) > 0          # words with positive probability
    codes, cdf = codes[keep], cdf[keep]
    words = _codes_to_words(codes.astype(np.uint32), sensor)
    thr = np.minimum(np.floor(cdf[:-1] * _TWO64), _MAX_U64_FLOAT).astype(np.uint64)
    buckets = np.arange(65536, dtype=np.uint64) << np.uint64(48)
    i_lo = np.searchsorted(thr, buckets, side="right")
    i_hi = np.searchsorted(thr, buckets + np.uint64((1 << 48) - 1), side="right")
    free = np.setdiff1d(np.arange(65536), words)
    if free.size:
        sentinel, dtype = int(free[0]), np.uint16
    else:
        sentinel, dtype = -1, np.int32
    guide = np.where(i_lo == i_hi, words[i_lo].astype(np.int64), sentinel).astype(dtype)
    return _WordSampler(thr, words, guide, sentinel)


# --------------------------------------------------------------------------------------------
# Frame
# --------------------------------------------------------------------------------------------

def _cosmic_rays(rng: np.random.Generator, rate: float, e_range, npx: int):
    """Single-pixel events: Poisson(rate) hits at uniform pixels, charge log-uniform in
    ``e_range`` (electrons). Returns flat indices and charges."""
    if rate == 0:
        return np.zeros(0, np.intp), np.zeros(0)
    n = int(rng.poisson(rate))
    idx = rng.integers(0, npx, size=n).astype(np.intp)
    lo, hi = math.log(e_range[0]), math.log(e_range[1])
    return idx, np.exp(rng.uniform(lo, hi, size=n))


def _read_out(k: np.ndarray, extra_charge: np.ndarray | float, sensor: SensorModel,
              rng: np.random.Generator) -> np.ndarray:
    """Stored words for collected charges ``k`` (+ deposited charge): full well, read noise, ADC."""
    kc = np.minimum(k + extra_charge, sensor.full_well_int).astype(np.float64)
    if sensor.read_noise_e > 0:
        kc += sensor.read_noise_e * rng.standard_normal(kc.shape)
    return electrons_to_words(kc, sensor)


def _check_cosmic(cosmic_rays_per_frame, cosmic_ray_e_range) -> None:
    _require(math.isfinite(cosmic_rays_per_frame) and cosmic_rays_per_frame >= 0,
             f"cosmic_rays_per_frame must be finite and >= 0, got {cosmic_rays_per_frame}")
    lo, hi = cosmic_ray_e_range
    _require(0 < lo <= hi and math.isfinite(hi), f"cosmic_ray_e_range must be 0 < lo <= hi, got "
             f"{cosmic_ray_e_range}")


def render_frame(u, v, electrons, sensor: SensorModel, psf: PSFModel, exposure_s: float,
                 rng: np.random.Generator, sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S,
                 gradient=None, cloud: CloudField | None = None,
                 cosmic_rays_per_frame: float = 0.0,
                 cosmic_ray_e_range: tuple[float, float] = (300.0, 3000.0)) -> np.ndarray:
    """One noisy frame, uint16 (height, width), from stars at pixel (u, v) with ``electrons``
    e- each in this exposure (see :func:`magnitude_to_electrons`).

    sky_e_per_px_s   uniform sky, e-/px/s (default: 21 mag/arcsec^2, module constants)
    gradient         optional (g_u, g_v), e-/px/s per pixel, about the image centre
    cloud            optional :class:`CloudField` (dims stars; the sky too if ``dims_sky``)
    cosmic_rays_per_frame  mean number of single-pixel charge events (Poisson), each depositing
                     a log-uniform charge in ``cosmic_ray_e_range`` electrons
    rng              numpy Generator: the same seed gives the same frame bit for bit.
    Noise model and sampling: module docstring. Exact for any input; fast (guide-table
    sampling of the background) when the sky is uniform.
    """
    _check_exposure(exposure_s)
    _require(isinstance(rng, np.random.Generator), f"rng must be a numpy Generator, got "
             f"{type(rng).__name__}")
    _check_cosmic(cosmic_rays_per_frame, cosmic_ray_e_range)
    u, v, electrons = _check_stars(u, v, electrons)
    cloud = _check_cloud(cloud, sensor)
    lam_bg = _background_lambda(sensor, exposure_s, sky_e_per_px_s, gradient, cloud)
    npx = sensor.width * sensor.height
    star_idx, star_val = _star_pixels(u, v, electrons, sensor, psf, cloud)
    hot = hot_pixel_indices(sensor)
    cr_idx, cr_e = _cosmic_rays(rng, cosmic_rays_per_frame, cosmic_ray_e_range, npx)
    idx = np.concatenate([star_idx, hot, cr_idx]).astype(np.intp)
    lam_x = np.concatenate([star_val, np.full(hot.size, sensor.hot_pixel_rate_e_per_s * exposure_s),
                            np.zeros(cr_idx.size)])
    dep = np.concatenate([np.zeros(star_idx.size + hot.size), cr_e])
    special, inv = np.unique(idx, return_inverse=True)
    lam_sp = np.bincount(inv, weights=lam_x, minlength=special.size)
    dep_sp = np.bincount(inv, weights=dep, minlength=special.size)
    if np.ndim(lam_bg) == 0:
        frame = _background_sampler(float(lam_bg), sensor).sample(rng, npx)
        lam_sp = lam_sp + float(lam_bg)
    else:
        lam_full = np.ascontiguousarray(lam_bg, dtype=np.float64).ravel()
        frame = _read_out(rng.poisson(lam_full), 0.0, sensor, rng)
        lam_sp = lam_sp + lam_full[special]
    frame[special] = _read_out(rng.poisson(lam_sp), np.floor(dep_sp), sensor, rng)
    return frame.reshape(sensor.shape)


def benchmark_render(n: int = 50, n_stars: int = 10, seed: int = 0) -> float:
    """Median wall time (s, ``time.perf_counter``) of rendering three default frames
    (1024 x 768, 12-bit, Gaussian PSF of 1 px, 0.15 s) with ``n_stars`` stars of magnitude 3-7
    each, over ``n`` repetitions (after one untimed warm-up that builds the cached tables)."""
    _require(n >= 1, f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    sensor, psf = SensorModel(), PSFModel()
    stars = [(rng.uniform(10, sensor.width - 10, n_stars), rng.uniform(10, sensor.height - 10, n_stars),
              magnitude_to_electrons(rng.uniform(3, 7, n_stars), DEFAULT_EXPOSURE_S))
             for _ in range(3)]

    def three_frames():
        for su, sv, se in stars:
            render_frame(su, sv, se, sensor, psf, DEFAULT_EXPOSURE_S, rng)

    three_frames()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        three_frames()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
