"""Tracking mode: measure one star near each predicted position, looking nowhere else
(:func:`extract_centroids_near`, :func:`extract_centroids_near_many`; docs/centroid.md,
"Tracking mode").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hil.centroid.frame import (
    CentroidError,
    Centroids,
    SATURATED_FRAME,
    _STAR_FIELDS,
    _check_frame,
    _check_saturation,
    _empty_stars,
    _finish,
    _frame_status,
    _packing_sample,
    _saturation_and_quantum,
)
from hil.centroid.detect import R_MIN_HOT, _kernel, _kernel_norm
from hil.centroid.psf_fit import _RHO_TABLE, _Windows
from hil.centroid.measure import (
    _Cands,
    _batches,
    _cands,
    _check_options,
    _collect,
    _fit_batches,
    _window_half,
)

def _check_predictions(predicted_uv, radius_px) -> np.ndarray:
    """Predicted positions as an (N, 2) float array, or CentroidError."""
    try:
        uv = np.asarray(predicted_uv, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CentroidError(f"predicted_uv is not numeric: {exc}", field="predicted_uv") from None
    if uv.size == 0:
        uv = uv.reshape(0, 2)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CentroidError(f"predicted_uv must have shape (N, 2) of (u, v) px, got {uv.shape}",
                            field="predicted_uv")
    if not np.all(np.isfinite(uv)):
        raise CentroidError("predicted_uv holds NaN or inf", field="predicted_uv")
    _check_radius(radius_px)
    return uv


def _check_radius(radius_px) -> None:
    """CentroidError unless the search radius is a positive finite number of pixels."""
    if not (isinstance(radius_px, (int, float, np.number)) and np.isfinite(radius_px)
            and radius_px > 0):
        raise CentroidError(f"radius_px must be a positive number of pixels, got {radius_px!r}",
                            field="radius_px")


def _frame_status_sampled(a: np.ndarray, saturation: float, sample: np.ndarray) -> tuple[float, str]:
    """:func:`_frame_status` from a strided sample of the frame (e.g. :func:`_packing_sample`),
    with a full-frame pass only when the sample cannot decide.

    The status is always the full frame's: a sample that varies proves the frame is not blank,
    and a frame with >= 99.9 % saturated pixels has at most 0.001 N_frame unsaturated pixels,
    so a sample with more unsaturated ones is an "ok" frame (whatever the sample's layout). The
    saturated fraction of an "ok" frame is the sample's (binomial standard error
    sqrt(f / N_sample), e.g. 0.0007 at f = 1 % on 1024x768)."""
    lo, hi = sample.min(), sample.max()
    n_sat = int(np.count_nonzero(sample >= saturation)) if hi >= saturation else 0
    unsat = sample.size - n_sat
    if lo == hi or unsat <= (1.0 - SATURATED_FRAME) * a.size + 1:
        return _frame_status(a, saturation)
    return n_sat / sample.size, "ok"


class _TrackFrame:
    """A checked frame for tracking mode with its predictions (N, 2) (u, v) px, saturation level
    and data step (ADU) and frame-level values, all from a strided sample of the frame (no
    full-frame pass on a normal frame)."""

    def __init__(self, frame, uv: np.ndarray, saturation):
        self.a = _check_frame(frame)
        self.uv = uv
        sample = _packing_sample(self.a)
        sat, self.quantum = _saturation_and_quantum(self.a, sample)
        self.sat = sat if saturation is None else float(saturation)
        sat_frac, status = _frame_status_sampled(self.a, self.sat, sample)
        self.level = dict(saturation_level=self.sat, saturated_fraction=sat_frac, status=status)


def _box_stats(raw: np.ndarray, valid: np.ndarray, full: np.ndarray, quantum: np.ndarray,
               frame_of: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Background (clipped mean) and noise (clipped rms) of each box (N, S, S) of raw pixel
    values (ADU), ``valid`` marking the usable pixels and ``full`` (N,) the boxes where all are;
    quantum: (N,) data step (ADU) of each box's frame, frame_of: (N,) its frame index.

    Clipping at +-3 sigma about the median keeps the stars out, sigma = median - 15.87 %
    quantile (>= the data step); the rms is divided by sqrt(0.97334), the variance of a unit
    normal cut at +-3, and floored at quantum / sqrt(12) (the frame's largest |median| sets the
    float64 floor of float frames). Empty boxes get neutral statistics; they hold no candidates.
    Integer frames are summed in integers, exactly.
    """
    n = raw.shape[0]
    flat = raw.reshape(n, -1)
    cnt = np.full(n, flat.shape[1])
    ok = None
    if not full.all():  # unusable pixels sort last; empty boxes: all zeros, all usable
        ok = valid.reshape(n, -1)
        cnt[~full] = ok[~full].sum(axis=1)
        empty = cnt == 0
        fill = np.inf if flat.dtype.kind == "f" else np.iinfo(flat.dtype).max
        flat = np.where(ok, flat, flat.dtype.type(fill))
        flat[empty] = 0
        ok = ok | empty[:, None]
        cnt[empty] = flat.shape[1]
    # order statistics are the same in any dtype; 8/16-bit integers sort fastest by radix
    radix = flat.dtype.kind in "ui" and flat.dtype.itemsize <= 2
    srt = np.sort(flat, axis=1, kind="stable" if radix else None)
    rows = np.arange(n)
    med = srt[rows, cnt // 2].astype(np.float64)
    lo = srt[rows, (cnt * 0.1587).astype(int)].astype(np.float64)
    s0 = np.maximum(med - lo, np.maximum(quantum, 1e-12))
    thr = 3.0 * s0  # an integer for integer frames (med, lo and the data step are)
    small = flat.dtype.kind == "u" and flat.dtype.itemsize <= 2
    sums = _clipped_sums_compiled(flat, med, lo, quantum, ok) if small else None
    if sums is not None:
        return _box_finish(med, *sums, quantum, frame_of, n_frames)
    if small and np.all(thr < 2 ** (8 * flat.dtype.itemsize - 1)):
        # unsigned 8/16-bit: the kept pixels are the integers in (med - thr, med + thr); their
        # deviations fit the signed type of the same width, so the wrapped difference is exact
        top = np.iinfo(flat.dtype).max
        m_i, t_i = med.astype(np.int64), thr.astype(np.int64)
        lo_i = np.minimum(np.maximum(m_i - t_i + 1, 0), top).astype(flat.dtype)
        hi_i = np.minimum(np.maximum(m_i + t_i - 1, 0), top).astype(flat.dtype)
        keep = np.greater_equal(flat, lo_i[:, None])
        keep &= np.less_equal(flat, hi_i[:, None])
        if ok is not None:
            keep &= ok
        dev = np.subtract(flat, med.astype(flat.dtype)[:, None])
        dev = dev.view(np.int16 if flat.dtype.itemsize == 2 else np.int8) * keep
        s1 = dev.sum(axis=1, dtype=np.int64).astype(np.float64)
        d = dev.astype(np.float64)  # integers: the sum of squares (< 2^53) is exact
        s2 = np.einsum("nk,nk->n", d, d)
    else:
        dev = np.subtract(flat, med[:, None], dtype=np.float64)
        keep = np.abs(dev) < thr[:, None]
        if ok is not None:
            keep &= ok
        d = np.where(keep, dev, 0.0)
        s1 = d.sum(axis=1)
        s2 = np.einsum("nk,nk->n", d, d)
    n_keep = keep.view(np.uint8).sum(axis=1, dtype=np.int32)
    return _box_finish(med, s1, s2, n_keep, quantum, frame_of, n_frames)


def _clipped_sums_compiled(flat, med, lo, quantum, ok):
    """(s1, s2, n_keep) of :func:`_box_stats`'s unsigned 8/16-bit path in one compiled pass
    (:func:`hil.centroid.kernels.clipped_int_sums`; exact integer sums, so the same numbers), or
    None when a box's 3 sigma is too wide for that path."""
    from hil.centroid import kernels

    n = flat.shape[0]
    s1, s2, n_keep = np.empty(n), np.empty(n), np.empty(n, np.int32)
    use_ok = ok is not None
    if not kernels.clipped_int_sums(flat, med, lo, np.asarray(quantum, float),
                                    ok if use_ok else np.ones((1, 1), bool), use_ok, s1, s2, n_keep):
        return None
    return s1, s2, n_keep


def _box_finish(med, s1, s2, n_keep, quantum, frame_of, n_frames):
    """Background and noise of :func:`_box_stats` from the median and the clipped sums."""
    k = np.maximum(n_keep, 2)
    mean = s1 / k
    ss = s2 - 2.0 * mean * s1 + n_keep * mean * mean  # sum (d - mean)^2 over the kept pixels
    var = np.maximum(ss, 0.0) / (k - 1)
    big = np.zeros(n_frames)
    np.maximum.at(big, frame_of, np.abs(med))
    floor = np.maximum(quantum, 1e-12 * (1.0 + big[frame_of])) / np.sqrt(12.0)
    return med + mean, np.maximum(np.sqrt(var / 0.97334), floor)


def _smooth_boxes(box: _Search, k1: np.ndarray, reach: int) -> tuple[np.ndarray, int]:
    """Smoothed centres of the search boxes: the separable filter ``k1`` (odd length) applied to
    each box with its unusable pixels set to 0 ('nearest' at the box edges), float64. Returns
    an (N, M, M) stack and a margin e: ``[:, e:M - e, e:M - e]`` are the (2 reach + 1)^2
    central pixels of the boxes (the rest is not valid).

    Only the central part that reaches them is filtered: the boxes are stacked into one image
    and filtered at once; rows and columns that mix two boxes lie within len(k1) // 2 of a cut
    edge and are dropped (boxes with too small a margin are padded by edge replication)."""
    kh = k1.size // 2
    half = box.half
    need = reach + kh
    m = min(need, half)
    sl = slice(half - m, half + m + 1)
    raw, usable = box.raw[:, sl, sl], box.usable[:, sl, sl]
    sub = raw.astype(np.float64) if box.full.all() else \
        np.where(usable, raw, np.zeros((), raw.dtype)).astype(np.float64)
    if need > half:
        sub = np.pad(sub, ((0, 0), (need - half, need - half), (need - half, need - half)),
                     mode="edge")
    n, size = sub.shape[0], 2 * need + 1
    out = cv2.sepFilter2D(sub.reshape(n * size, size), cv2.CV_64F, k1, k1,
                          borderType=cv2.BORDER_REPLICATE).reshape(n, size, size)
    return out, kh


@dataclass
class _Search:
    """Gathered search boxes of the windows of all frames (tracking mode)."""

    raw: np.ndarray       # (N, S, S) pixel values (frames' common dtype), clipped to the frame
    usable: np.ndarray    # (N, S, S) inside the frame, in a box mostly inside
    cr: np.ndarray        # (N,) box centre row (rounded prediction), px
    cc: np.ndarray        # (N,) box centre column, px
    frame_of: np.ndarray  # (N,) frame index
    pred: np.ndarray      # (N,) prediction index within its frame
    full: np.ndarray      # (N,) every pixel of the box usable
    half: int


def _gather_boxes(tracks: list[_TrackFrame], half: int) -> _Search:
    """Boxes of half-size ``half`` px about the rounded predictions of every frame; a box with
    fewer than 4 half usable pixels (mostly off the frame) is unusable as a whole. One compiled
    copy per frame (:func:`hil.centroid.kernels.gather_boxes`), indices clipped to the frame."""
    from hil.centroid import kernels

    n = sum(t.uv.shape[0] for t in tracks)
    s = 2 * half + 1
    dtype = np.result_type(*[t.a.dtype for t in tracks])
    raw = np.empty((n, s, s), dtype)
    inside = np.empty((n, s, s), bool)
    cr = np.round(np.concatenate([t.uv[:, 1] for t in tracks])).astype(np.int64)
    cc = np.round(np.concatenate([t.uv[:, 0] for t in tracks])).astype(np.int64)
    frame_of = np.concatenate([np.full(t.uv.shape[0], k) for k, t in enumerate(tracks)])
    pred = np.concatenate([np.arange(t.uv.shape[0]) for t in tracks])
    count = np.empty(n, np.int64)
    lo = 0
    for t in tracks:
        hi = lo + t.uv.shape[0]
        a = t.a if t.a.dtype == dtype else t.a.astype(dtype)
        count[lo:hi] = kernels.gather_boxes(a, cr[lo:hi], cc[lo:hi], half, raw[lo:hi], inside[lo:hi])
        lo = hi
    return _Search(raw, inside, cr, cc, frame_of, pred, count == s * s, half)


def _track_candidates(box: _Search, uv: np.ndarray, radius_px: float, sigma_f: float,
                      sigma_threshold: float, bg: np.ndarray, noise: np.ndarray):
    """Significant local maxima within ``radius_px`` of each prediction (uv: (N, 2) px, one per
    box): box index, row and column offsets from the box centre, significance, and the peak
    and 4-neighbour mean above ``bg`` (ADU) for the hot-pixel test.

    The significance is (smoothed - bg) / (noise sqrt(sum K^2)) of the box with unusable pixels
    set to 0; a maximum is >= its 8 neighbours (the search: :func:`hil.centroid.kernels.box_maxima`,
    one compiled pass over the smoothed boxes)."""
    reach = int(np.ceil(radius_px))
    k1 = _kernel(sigma_f)
    knorm = _kernel_norm(sigma_f)
    sm, e = _smooth_boxes(box, k1, reach + 1)  # valid: the search square and a 1-px rim
    from hil.centroid import kernels

    rim = e + 1  # outside the search square: no candidates
    size = sm.size
    ib, dy, dx = np.empty(size, np.int64), np.empty(size, np.int64), np.empty(size, np.int64)
    sig = np.empty(size)
    k = kernels.box_maxima(sm, rim, bg, noise, sigma_threshold * knorm * (1.0 - 1e-9), knorm,
                           box.usable, box.half, box.cr, box.cc, np.ascontiguousarray(uv[:, 0]),
                           np.ascontiguousarray(uv[:, 1]), float(radius_px) ** 2,
                           float(sigma_threshold), ib, dy, dx, sig)
    ib, dy, dx, sig = ib[:k], dy[:k], dx[:k], sig[:k]
    h = box.half
    raw = box.raw
    by, bx = h + dy, h + dx
    peak = raw[ib, by, bx].astype(np.float64) - bg[ib]
    nb = (raw[ib, by - 1, bx].astype(np.float64) + raw[ib, by + 1, bx] + raw[ib, by, bx - 1]
          + raw[ib, by, bx + 1]) / 4.0 - bg[ib]
    return ib, dy, dx, sig, peak, nb


def _best_per_box(ib: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices of the highest finite ``score`` of each box ``ib`` (first one on ties), by box."""
    order = np.lexsort((-score, ib))
    first = np.ones(order.size, dtype=bool)
    first[1:] = ib[order][1:] != ib[order][:-1]
    return order[first & np.isfinite(score[order])]


def _check_many(frames, predicted_uv, radius_px, saturation) -> list[_TrackFrame]:
    """The frames and predictions checked and paired, or CentroidError naming the frame."""
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        raise CentroidError("frames must be a list of 2-D frames, got a single 2-D array",
                            field="frames")
    try:
        frames, predicted_uv = list(frames), list(predicted_uv)
    except TypeError:
        raise CentroidError("frames and predicted_uv must be lists (one entry per frame)",
                            field="frames") from None
    if len(frames) != len(predicted_uv):
        raise CentroidError(f"{len(frames)} frames but {len(predicted_uv)} prediction arrays; "
                            "give one (N_i, 2) array per frame", field="predicted_uv")
    _check_saturation(saturation)
    _check_radius(radius_px)
    tracks = []
    for k, (frame, pred) in enumerate(zip(frames, predicted_uv)):
        try:
            tracks.append(_TrackFrame(frame, _check_predictions(pred, radius_px), saturation))
        except CentroidError as exc:
            prefix = f"frames[{k}]: " if len(frames) > 1 else ""
            raise CentroidError(prefix + exc.message, field=exc.field) from None
    return tracks


def extract_centroids_near_many(frames, predicted_uv, radius_px: float, *,
                                sigma_threshold: float = 5.0, saturation: float | None = None,
                                psf_sigma: float | None = None,
                                gain_e_per_adu: float | None = None) -> list[Centroids]:
    """Tracking mode on several frames at once (e.g. the three cameras of one sample).

    frames: list of 2-D images (ADU); predicted_uv: list of (N_i, 2) predicted (u, v) px, one
    per frame; the other arguments as in :func:`extract_centroids_near`, the same for every
    frame. Returns one :class:`Centroids` per frame, each the same (to rounding) as
    ``extract_centroids_near`` of that frame alone: the windows of all frames are searched and
    fitted together (one vectorised pass), each star's fit stopping on its own.
    """
    _check_options(sigma_threshold, 1, psf_sigma, gain_e_per_adu)
    tracks = _check_many(frames, predicted_uv, radius_px, saturation)
    live = [k for k, t in enumerate(tracks) if t.level["status"] == "ok" and t.uv.shape[0]]
    found = _track(tracks, live, radius_px, sigma_threshold, psf_sigma, gain_e_per_adu)
    out = []
    for k, t in enumerate(tracks):
        stars, counts = found.get(k, (_empty_stars(), {}))
        out.append(_finish(stars, max(t.uv.shape[0], 1), **t.level, **counts))
    return out


def _frame_sigmas(fr: np.ndarray, peak: np.ndarray, nb: np.ndarray, usable: np.ndarray,
                  n_frames: int, count: int = 15) -> np.ndarray:
    """PSF sigma (px) of each frame from the median neighbour/peak ratio of its first ``count``
    usable candidates (``fr`` sorted; as :func:`_sigma_guess`), 1 px where fewer than 3."""
    f = fr[usable]
    rho = nb[usable] / np.maximum(peak[usable], 1e-30)
    rank = np.arange(f.size) - np.searchsorted(f, f, side="left")
    first = rank < count
    table = np.full((n_frames, count), np.inf)
    table[f[first], rank[first]] = rho[first]
    n = np.bincount(f[first], minlength=n_frames)
    srt = np.sort(table, axis=1)
    rows = np.arange(n_frames)
    med = 0.5 * (srt[rows, np.maximum(n - 1, 0) // 2] + srt[rows, n // 2])  # as np.median
    return np.where(n >= 3, np.interp(np.where(n >= 3, med, 0.0), *_RHO_TABLE), 1.0)


def _box_windows(box: _Search, ib: np.ndarray, cd: "_Cands", idx: np.ndarray, h: int,
                 frames: list[np.ndarray]) -> _Windows:
    """Fit windows of half-size h px about candidates ``idx`` of ``cd`` (found in search boxes
    ``ib``): cut from their boxes where they lie inside them, else gathered from the frame, with
    indices clipped to it (as :func:`_gather`)."""
    r, c, fr = cd.r[idx], cd.c[idx], cd.fr[idx]
    off = np.arange(-h, h + 1)
    ys, xs = r[:, None] + off, c[:, None] + off
    rows, cols = cd.shape_f[fr, 0], cd.shape_f[fr, 1]
    inside = (((ys >= 0) & (ys < rows[:, None]))[:, :, None]
              & ((xs >= 0) & (xs < cols[:, None]))[:, None, :])
    by, bx = r - box.cr[ib] + box.half, c - box.cc[ib] + box.half
    s = box.raw.shape[1]
    inb = (by >= h) & (by + h < s) & (bx >= h) & (bx + h < s)
    if inb.all():
        data = box.raw[ib[:, None, None], (by[:, None] + off)[:, :, None],
                       (bx[:, None] + off)[:, None, :]].astype(np.float64)
    else:
        data = np.empty((idx.size, 2 * h + 1, 2 * h + 1))
        k = np.nonzero(inb)[0]
        data[k] = box.raw[ib[k, None, None], (by[k, None] + off)[:, :, None],
                          (bx[k, None] + off)[:, None, :]]
        for j in np.unique(fr[~inb]):
            k = np.nonzero(~inb & (fr == j))[0]
            hj, wj = frames[j].shape
            data[k] = frames[j][np.minimum(np.maximum(ys[k], 0), hj - 1)[:, :, None],
                                np.minimum(np.maximum(xs[k], 0), wj - 1)[:, None, :]]
    level = cd.sat_f[fr]
    sat = inside & (data >= level[:, None, None])
    return _Windows(data, xs.astype(float), ys.astype(float), inside & ~sat, sat, level)


def _track(tracks, live, radius_px, sigma_threshold, psf_sigma, gain) -> dict:
    """Stars and candidate counts of the frames ``live`` (indices into tracks), by frame."""
    if not live:
        return {}
    use = [tracks[k] for k in live]
    nf = len(use)
    fit_sigma = psf_sigma is None
    sigma_f = float(psf_sigma) if psf_sigma is not None else 1.0
    half = int(np.ceil(radius_px)) + _window_half(max(sigma_f, 1.5), fit_sigma) + 2
    box = _gather_boxes(use, half)
    uv = np.concatenate([t.uv for t in use])
    quantum = np.array([t.quantum for t in use])[box.frame_of]
    bg, noise = _box_stats(box.raw, box.usable, box.full, quantum, box.frame_of, nf)
    ib, dy, dx, sig, peak, nb = _track_candidates(box, uv, radius_px, sigma_f, sigma_threshold,
                                                  bg, noise)
    hot = nb < 0.5 * R_MIN_HOT * peak  # :func:`_hot_pixel`
    n_cand = np.bincount(box.frame_of[ib], minlength=nf)
    n_hot = np.bincount(box.frame_of[ib[hot]], minlength=nf)
    pick = _best_per_box(ib, np.where(hot, -np.inf, sig))
    ib, dy, dx, sig, peak, nb = ib[pick], dy[pick], dx[pick], sig[pick], peak[pick], nb[pick]
    fr = box.frame_of[ib]
    sat_f = np.array([t.sat for t in use])
    unsat = box.raw[ib, box.half + dy, box.half + dx] < sat_f[fr]
    s0_f = _frame_sigmas(fr, peak, nb, unsat, nf) if fit_sigma else np.full(nf, sigma_f)
    frames = [t.a for t in use]
    cd = _cands(frames, fr, box.cr[ib] + dy, box.cc[ib] + dx, sig, bg[ib], noise[ib],
                box.pred[ib], s0_f, sat_f, ~unsat)
    batches = _batches(cd, fit_sigma=fit_sigma, span_frames=True,
                       gather=lambda idx, h: _box_windows(box, ib[idx], cd, idx, h, frames))
    fits = _fit_batches(cd, batches, fit_sigma=fit_sigma, gain=gain, per_star=True)
    stars = _collect(cd, batches, fits, fit_sigma, gain)
    first = np.concatenate([[0], np.cumsum([t.uv.shape[0] for t in use])[:-1]])
    at = uv[first[stars["frame"]] + stars["prediction"]]
    near = np.hypot(stars["u"] - at[:, 0], stars["v"] - at[:, 1]) <= radius_px + 1.0
    out = {}
    for j in range(nf):
        m = near & (stars["frame"] == j)
        counts = dict(n_candidates=int(n_cand[j]), n_rejected_hot=int(n_hot[j]))
        out[live[j]] = ({k: stars[k][m] for k in _STAR_FIELDS}, counts)
    return out


def extract_centroids_near(frame, predicted_uv, radius_px: float, *, sigma_threshold: float = 5.0,
                           saturation: float | None = None, psf_sigma: float | None = None,
                           gain_e_per_adu: float | None = None) -> Centroids:
    """Tracking mode: measure one star near each predicted position, looking nowhere else.

    frame: 2-D image (ADU); predicted_uv: (N, 2) predicted (u, v) px; radius_px: search radius
    (px) about each prediction. In each window the background and noise are the clipped mean and
    rms of a box of half-size radius + fit window + 2 px; the most significant local maximum of
    the matched-filtered box within ``radius_px`` that passes ``sigma_threshold`` and the hot-pixel
    test is fitted as in :func:`extract_centroids`, except that each star's fit stops on its
    own. Stars whose fitted centre lies more than ``radius_px + 1`` px from its prediction are
    dropped; a star claimed by two predictions is reported once. ``Centroids.prediction`` gives
    the index of each star's prediction; the result is sorted by flux, brightest first.

    The saturation level, data step and status come from a strided sample of the frame (no
    full-frame pass on a normal frame; the status is exact, the saturated fraction of an "ok"
    frame is the sample's, see :func:`_frame_status_sampled`). For several frames at once use
    :func:`extract_centroids_near_many`.
    """
    return extract_centroids_near_many([frame], [predicted_uv], radius_px,
                                       sigma_threshold=sigma_threshold, saturation=saturation,
                                       psf_sigma=psf_sigma, gain_e_per_adu=gain_e_per_adu)[0]
