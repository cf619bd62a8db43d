"""Resampling onto the dataset grid: streaming anti-alias FIR, then linear interpolation.

The grid is absolute: sample k sits at k * period_ns, so topics resampled independently meet on
the same stamps and their overlap is an intersection of integer indices. Decimating a fast
source (1 kHz -> 100 Hz) first runs a linear-phase Kaiser FIR low-pass chunk by chunk
(overlap-save; only the last taps-1 inputs are kept), and each output is given the stamp of the
input at the filter's centre, so the filter adds no delay (zero phase, like filtfilt, but
streaming). Only the decimated stream is kept: in memory, or (`GridStore` with a spill file)
appended to a file in blocks and read back range by range, so memory does not grow with the file.
"""

from __future__ import annotations

import bisect
import itertools
import math
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import SchemaError
from pipeline.recipe import AntiAliasSpec

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]
MAX_TAPS = 1 << 16  # 100 kHz -> 100 Hz needs ~18 000
MAX_UPSAMPLE = 100  # grid samples per source sample; check_rate refuses far fewer later
GRID_BLOCK = 1 << 18  # grid samples interpolated at once, so memory per push is bounded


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
    if numtaps > MAX_TAPS:  # a stamp unit taken wrongly; the taps would not fit in memory
        raise SchemaError(
            f"decimating {source_hz:.3g} Hz to {rate_hz:g} Hz needs {numtaps} filter taps "
            f"(more than {MAX_TAPS}): check the stamps' unit"
        )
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


class GridStore:
    """One resampled stream: runs of consecutive grid indices and their values (rows, width).

    Values stay in memory by default; with `spill` (a file path) they are appended to that file
    block by block and `take` reads a row range back, so memory does not grow with the stream.
    Grid indices are kept as runs (first index, rows, first row), a few per stream.
    """

    def __init__(self, width: int, spill: Path | None = None) -> None:
        self.width = width
        self.runs: list[list[int]] = []  # [first grid index, rows, first row]
        self.rows = 0
        self._chunks: list[F64] = []
        self._values: F64 | None = None
        self._spill = spill
        self._fh: BinaryIO | None = None if spill is None else spill.open("wb")

    def append(self, k: I64, values: F64) -> None:
        """Add rows (n, width) at strictly increasing grid indices k (n,) after all others."""
        if len(k) == 0:
            return
        breaks = (np.flatnonzero(np.diff(k) != 1) + 1).tolist()
        for a, b in itertools.pairwise([0, *breaks, len(k)]):
            k0 = int(k[a])
            last = self.runs[-1] if self.runs else None
            if last is not None and last[0] + last[1] == k0:
                last[1] += b - a
            else:
                self.runs.append([k0, b - a, self.rows])
            self.rows += b - a
        v = np.ascontiguousarray(values, dtype=np.float64)
        if self._fh is not None:
            self._fh.write(v.tobytes())
        else:
            self._chunks.append(v)

    def close(self) -> None:
        """Finish appending (flush the spill file, or join the in-memory blocks)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        elif self._spill is None and self._values is None:
            self._values = (
                np.concatenate(self._chunks)
                if self._chunks
                else np.empty((0, self.width), np.float64)
            )
            self._chunks = []

    def k(self) -> I64:
        """All grid indices (rows,) int64."""
        if not self.runs:
            return np.empty(0, np.int64)
        return np.concatenate([np.arange(k0, k0 + n, dtype=np.int64) for k0, n, _ in self.runs])

    def values(self) -> F64:
        """All values (rows, width); the whole stream, so only for a store kept in memory."""
        self.close()
        if self._values is None:
            return self.take(self.runs[0][0], self.rows) if self.runs else self._empty()
        return self._values

    def _empty(self) -> F64:
        return np.empty((0, self.width), np.float64)

    def take(self, k0: int, n: int) -> F64:
        """Values (n, width) at grid indices k0 .. k0 + n - 1, which must lie in one run."""
        self.close()
        if n == 0:
            return self._empty()
        i = bisect.bisect_right([r[0] for r in self.runs], k0) - 1
        if i < 0 or k0 + n > self.runs[i][0] + self.runs[i][1]:
            raise ValueError(f"grid indices {k0}..{k0 + n - 1} are not one run of the stream")
        row = self.runs[i][2] + (k0 - self.runs[i][0])
        if self._values is not None:
            return self._values[row : row + n]
        assert self._spill is not None
        flat = np.fromfile(
            self._spill, dtype=np.float64, count=n * self.width, offset=row * self.width * 8
        )
        return flat.reshape(n, self.width)


def intersect_runs(stores: list[GridStore]) -> list[tuple[int, int]]:
    """[first, stop) grid-index ranges present in every store: the topics' common grid as runs.

    Equal to `contiguous_runs(common_grid(...))` in grid indices, without materialising them.
    """
    if not stores:
        return []
    common = [(k0, k0 + n) for k0, n, _ in stores[0].runs]
    for store in stores[1:]:
        other = [(k0, k0 + n) for k0, n, _ in store.runs]
        out: list[tuple[int, int]] = []
        i = j = 0
        while i < len(common) and j < len(other):
            lo, hi = max(common[i][0], other[j][0]), min(common[i][1], other[j][1])
            if lo < hi:
                out.append((lo, hi))
            if common[i][1] < other[j][1]:
                i += 1
            else:
                j += 1
        common = out
    merged: list[tuple[int, int]] = []
    for lo, hi in common:  # maximal runs never touch, but merge to be sure
        if merged and merged[-1][1] == lo:
            merged[-1] = (merged[-1][0], hi)
        else:
            merged.append((lo, hi))
    return merged


class StreamResampler:
    """Resample one stream of pieces onto the grid k * period_ns, segment by segment.

    width: number of value columns. taps: FIR from `design_anti_alias`, or None; hold: take the
    last sample at or before each grid stamp instead of interpolating (no filter); mean: each
    grid value is the mean of the segment's samples in [kP - P/2, kP + P/2) (recipe
    `anti_alias.method: mean`, the detector runtime's own decimation; no taps, no interpolation,
    a period without samples gives no grid value). A segment
    never borrows samples from another: at a gap the filter is flushed (edges padded by odd
    reflection of the last samples, like filtfilt's "odd" padding) and restarted, and at least
    one grid index is left between two segments, so even a gap shorter than the period splits.
    """

    def __init__(
        self,
        period_ns: int,
        width: int,
        taps: F64 | None,
        *,
        hold: bool = False,
        mean: bool = False,
        store: GridStore | None = None,
        label: str = "stream",
    ) -> None:
        self.period_ns = period_ns
        self.label = label  # names file, topic and stamp in errors
        self.width = width
        self.hold = hold  # zero-order hold (integer codes such as the controller mode)
        self.mean = mean and not hold
        self.taps = None if hold or self.mean else taps
        self._half = 0 if taps is None else (len(taps) - 1) // 2
        self.store = store if store is not None else GridStore(width)  # the resampled output
        self._active = False
        self._emitted_k: int | None = None  # last grid index given out, over all segments
        self._samples = 0  # source samples interpolated and grid samples given out, for the
        self._grid_rows = 0  # bound on the grid (MAX_UPSAMPLE)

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
        self._bin: tuple[int, F64, int] | None = None  # mean: open period (k, sum, count)

    def push(self, t_ns: I64, values: F64) -> None:
        """Feed consecutive samples of the current segment: (n,) int64 stamps, (n, width)."""
        if not self._active:
            self.start_segment()
        if len(t_ns) == 0:
            return
        if self.mean:
            self._average(t_ns, values)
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

    def _average(self, t_ns: I64, values: F64) -> None:
        """Period means of consecutive samples; the last period stays open for the next push."""
        P = self.period_ns
        k = (t_ns + P // 2) // P
        if self._bin is None and self._emitted_k is not None:
            keep = k >= self._emitted_k + 2  # a grid index between segments, as when filtering
            t_ns, values, k = t_ns[keep], values[keep], k[keep]
            if len(k) == 0:
                return
        starts = np.concatenate([[0], np.flatnonzero(np.diff(k)) + 1])
        sums = np.add.reduceat(np.asarray(values, np.float64), starts, axis=0)
        counts = np.diff(np.concatenate([starts, [len(k)]]))
        ks = k[starts]
        if self._bin is not None:
            k0, s0, n0 = self._bin
            if int(ks[0]) == k0:
                sums[0] = s0 + sums[0]
                counts[0] += n0
            else:
                self._emit_means(np.array([k0], np.int64), s0[None, :], np.array([n0]))
        self._emit_means(ks[:-1], sums[:-1], counts[:-1])
        self._bin = (int(ks[-1]), sums[-1].copy(), int(counts[-1]))

    def _emit_means(self, k: I64, sums: F64, counts: NDArray[np.int64]) -> None:
        if len(k) == 0:
            return
        self.store.append(np.asarray(k, np.int64), sums / counts[:, None])
        self._emitted_k = int(k[-1])

    def end_segment(self) -> None:
        """Flush the filter of the current segment (if any) and close it."""
        if not self._active:
            return
        if self.mean and self._bin is not None:
            k0, s0, n0 = self._bin
            self._emit_means(np.array([k0], np.int64), s0[None, :], np.array([n0]))
            self._bin = None
        if self.taps is not None and self._history is not None and self._half > 0:
            h = self._history  # odd extension after the last sample
            pad = 2.0 * h[-1] - h[-2 : -self._half - 2 : -1]
            self._filter(np.empty(0, np.int64), pad)
        self._active = False

    def _interpolate(self, t_ns: I64, y: F64) -> None:
        if len(t_ns) == 0:
            return
        self._samples += len(t_ns)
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
            count = last_k - self._next_k + 1
            if self._grid_rows + count > MAX_UPSAMPLE * self._samples + GRID_BLOCK:
                span = (int(tt[-1]) - int(tt[0])) / 1e9
                raise SchemaError(
                    f"{self.label}: {len(tt)} samples spanning {span:.6g} s would give "
                    f"{count} grid samples at {1e9 / P:g} Hz (more than {MAX_UPSAMPLE} per "
                    "sample): check the stamps' unit and quality.gap_tolerance_s"
                )
            self._grid_rows += count
            tx = (tt - self._origin).astype(np.float64)
            for k0 in range(self._next_k, last_k + 1, GRID_BLOCK):
                k = np.arange(k0, min(k0 + GRID_BLOCK, last_k + 1), dtype=np.int64)
                tq = (k * P - self._origin).astype(np.float64)
                if self.hold:
                    out = np.asarray(yy[np.searchsorted(tx, tq, side="right") - 1], np.float64)
                else:
                    out = np.empty((len(k), self.width), np.float64)
                    for j in range(self.width):
                        out[:, j] = np.interp(tq, tx, yy[:, j])
                self.store.append(k, out)
            self._next_k = last_k + 1
            self._emitted_k = last_k
        self._anchor_t = int(t_ns[-1])
        self._anchor_v = y[-1].copy()

    def finish(self) -> GridStore:
        """Flush the last segment and close the store of everything resampled."""
        self.end_segment()
        self.store.close()
        return self.store

    def result(self) -> tuple[I64, F64]:
        """Grid indices (M,) int64 and values (M, width) of everything resampled so far."""
        store = self.finish()
        return store.k(), store.values()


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


__all__ = [
    "GridStore",
    "StreamResampler",
    "common_grid",
    "contiguous_runs",
    "design_anti_alias",
    "intersect_runs",
    "take_on_grid",
]
