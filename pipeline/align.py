"""Resampling onto the dataset grid: streaming anti-alias FIR, then linear interpolation.

The grid is absolute: sample k sits at k * period_ns, so topics resampled independently meet on
the same stamps and their overlap is an intersection of integer indices. Decimating a fast
source (1 kHz -> 100 Hz) first runs a linear-phase Kaiser FIR low-pass chunk by chunk
(overlap-save; only the last taps-1 inputs are kept), and each output is given the stamp of the
input at the filter's centre, so the filter adds no delay (zero phase, like filtfilt, but
streaming). Only the decimated stream is kept in memory.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import NDArray

from pipeline.recipe import AntiAliasSpec

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]


def design_anti_alias(source_hz: float, rate_hz: float, spec: AntiAliasSpec) -> F64 | None:
    """Odd-length low-pass FIR taps for decimating source_hz -> rate_hz, or None when not needed.

    Pass band up to (cutoff - transition / 2) x the output Nyquist, stop band from
    (cutoff + transition / 2) x it, attenuation_db in the stop band.
    """
    if source_hz < spec.min_ratio * rate_hz:
        return None
    nyq_in, nyq_out = source_hz / 2.0, rate_hz / 2.0
    # Kaiser's design formulas (as scipy.signal.kaiserord/firwin; numpy only, because importing
    # scipy.signal alone costs ~70 MB of resident memory in every worker).
    a = spec.attenuation_db
    width = spec.transition * nyq_out / nyq_in  # transition width, fraction of input Nyquist
    numtaps = math.ceil((a - 7.95) / (2.285 * math.pi * width)) + 1
    numtaps |= 1  # odd: a whole-sample centre, so the delay compensation is exact
    if a > 50:
        beta = 0.1102 * (a - 8.7)
    elif a > 21:
        beta = 0.5842 * (a - 21) ** 0.4 + 0.07886 * (a - 21)
    else:
        beta = 0.0
    fc = spec.cutoff * nyq_out / nyq_in  # cutoff, fraction of input Nyquist
    n = np.arange(numtaps) - (numtaps - 1) / 2.0
    taps = fc * np.sinc(fc * n) * np.kaiser(numtaps, beta)
    return np.asarray(taps / taps.sum(), dtype=np.float64)  # unit gain at DC


def _convolve_valid(x: F64, taps: F64) -> F64:
    """'valid' convolution of each column of x (n, w) with taps (N,): (n - N + 1, w), by FFT."""
    n = len(x)
    nfft = 1 << (n - 1).bit_length()
    spectrum = np.fft.rfft(x, nfft, axis=0) * np.fft.rfft(taps, nfft)[:, None]
    full = np.fft.irfft(spectrum, nfft, axis=0)
    return np.asarray(full[len(taps) - 1 : n], dtype=np.float64)


class StreamResampler:
    """Resample one stream of pieces onto the grid k * period_ns, segment by segment.

    width: number of value columns. taps: FIR from `design_anti_alias`, or None; hold: take the
    last sample at or before each grid stamp instead of interpolating (no filter). A segment
    never borrows samples from another: at a gap the filter is flushed (edges padded by odd
    reflection of the last samples, like filtfilt's "odd" padding) and restarted, and at least
    one grid index is left between two segments, so even a gap shorter than the period splits.
    """

    def __init__(self, period_ns: int, width: int, taps: F64 | None, *, hold: bool = False) -> None:
        self.period_ns = period_ns
        self.width = width
        self.taps = None if hold else taps
        self.hold = hold  # zero-order hold (integer codes such as the controller mode)
        self._half = 0 if taps is None else (len(taps) - 1) // 2
        self._out_k: list[I64] = []
        self._out_v: list[F64] = []
        self._active = False
        self._emitted_k: int | None = None  # last grid index given out, over all segments

    def start_segment(self) -> None:
        """Begin a new segment (flushing the current one)."""
        self.end_segment()
        self._active = True
        self._history: F64 | None = None  # last taps-1 inputs
        self._pending_t: I64 = np.empty(0, np.int64)  # stamps awaiting their centred output
        self._skip = self._half
        self._anchor_t: int | None = None  # last filtered sample (left end for interpolation)
        self._anchor_v: F64 | None = None
        self._next_k: int | None = None
        self._origin = 0

    def push(self, t_ns: I64, values: F64) -> None:
        """Feed consecutive samples of the current segment: (n,) int64 stamps, (n, width)."""
        if not self._active:
            self.start_segment()
        if len(t_ns) == 0:
            return
        if self.taps is None:
            self._interpolate(t_ns, values)
            return
        if self._history is None:
            # odd extension before the first sample (filtfilt's padtype "odd"): keeps trends
            m = min(self._half, len(values) - 1)
            pre = 2.0 * values[0] - values[m:0:-1]
            fill = np.repeat(pre[:1] if m else values[:1], 2 * self._half - m, axis=0)
            self._history = np.concatenate([fill, pre])
            self._origin = int(t_ns[0])
        self._filter(t_ns, values)

    def _filter(self, t_ns: I64, values: F64) -> None:
        assert self.taps is not None and self._history is not None
        x = np.concatenate([self._history, values])
        y = _convolve_valid(x, self.taps)
        self._history = x[-(len(self.taps) - 1) :]
        pending = np.concatenate([self._pending_t, t_ns])
        drop = min(self._skip, len(y))
        self._skip -= drop
        y = y[drop:]
        self._pending_t = pending[len(y) :]
        self._interpolate(pending[: len(y)], np.asarray(y, dtype=np.float64))

    def end_segment(self) -> None:
        """Flush the filter of the current segment (if any) and close it."""
        if not self._active:
            return
        if self.taps is not None and self._history is not None and self._half > 0:
            h = self._history  # odd extension after the last sample
            pad = 2.0 * h[-1] - h[-2 : -self._half - 2 : -1]
            self._filter(np.empty(0, np.int64), pad)
        self._active = False

    def _interpolate(self, t_ns: I64, y: F64) -> None:
        if len(t_ns) == 0:
            return
        P = self.period_ns
        if self._anchor_t is None:
            self._origin = int(t_ns[0])
            self._next_k = -(-int(t_ns[0]) // P)  # ceil
            if self._emitted_k is not None:
                # A gap shorter than one period would make two segments one run of indices
                # (or repeat an index): keep at least one grid index between segments.
                self._next_k = max(self._next_k, self._emitted_k + 2)
            tt, yy = t_ns, y
        else:
            tt = np.concatenate([np.array([self._anchor_t], np.int64), t_ns])
            assert self._anchor_v is not None
            yy = np.concatenate([self._anchor_v[None, :], y])
        assert self._next_k is not None
        last_k = int(t_ns[-1]) // P
        if last_k >= self._next_k:
            k = np.arange(self._next_k, last_k + 1, dtype=np.int64)
            tq = (k * P - self._origin).astype(np.float64)
            tx = (tt - self._origin).astype(np.float64)
            if self.hold:
                out = np.asarray(yy[np.searchsorted(tx, tq, side="right") - 1], np.float64)
            else:
                out = np.empty((len(k), self.width), np.float64)
                for j in range(self.width):
                    out[:, j] = np.interp(tq, tx, yy[:, j])
            self._out_k.append(k)
            self._out_v.append(out)
            self._next_k = last_k + 1
            self._emitted_k = last_k
        self._anchor_t = int(t_ns[-1])
        self._anchor_v = y[-1].copy()

    def result(self) -> tuple[I64, F64]:
        """Grid indices (M,) int64 and values (M, width) of everything resampled so far."""
        self.end_segment()
        if not self._out_k:
            return np.empty(0, np.int64), np.empty((0, self.width), np.float64)
        return np.concatenate(self._out_k), np.concatenate(self._out_v)


def common_grid(grids: list[I64]) -> I64:
    """Grid indices present in every stream (the overlap of all topics, gaps excluded)."""
    if not grids:
        return np.empty(0, np.int64)
    common = grids[0]
    for g in grids[1:]:
        common = np.intersect1d(common, g, assume_unique=True)
    return common


def contiguous_runs(k: I64) -> list[tuple[int, int]]:
    """[start, stop) positions of the runs of consecutive grid indices in sorted `k`."""
    if len(k) == 0:
        return []
    breaks = (np.flatnonzero(np.diff(k) != 1) + 1).tolist()
    bounds = [0, *breaks, len(k)]
    return list(itertools.pairwise(bounds))


def take_on_grid(k_stream: I64, values: F64, k: I64) -> F64:
    """Rows of a resampled stream (k_stream sorted) at grid indices k (all present).

    A view (no copy) when k is one run of the stream's indices, the usual case.
    """
    if len(k) == 0:
        return values[:0]
    start = int(np.searchsorted(k_stream, k[0]))
    stop = start + len(k)
    if stop <= len(k_stream) and k_stream[stop - 1] == k[-1]:
        return values[start:stop]
    return np.asarray(values[np.searchsorted(k_stream, k)], dtype=np.float64)


__all__ = ["StreamResampler", "common_grid", "contiguous_runs", "design_anti_alias", "take_on_grid"]
