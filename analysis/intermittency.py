"""Intermittency: the correlation matrix of strain fields between frames and its row kurtosis.

``C_ij`` is the Pearson correlation of the strain fields of frames i and j over
a common mask (the paper's Methods): the gel's windows, on the Hencky strain
field of each configuration (accumulated from the reference, on the material
points of the reference grid) by default, per-step fields as an option (the
caller chooses what it adds). Each row is normalised once (centred, unit
norm); a new frame then costs one matrix-vector product with the stored rows:
O(N M) for N frames of history and M windows. The history is a ring buffer of
``history_frames`` rows, so memory and time per frame stay bounded.

Kurtosis is Pearson's (non-excess): ``m4 / m2^2`` of a row's entries, the
diagonal included. Live, only the causal part of the newest row exists
(`CorrelationHistory.add` returns its kurtosis); offline the full matrix of the
frames in the history is available (`CorrelationHistory.matrix`).

Inside the common mask, a non-finite entry is replaced by its row's mean (so
it adds nothing to the correlation) and counted. A row with zero variance (or
no finite entry) has no correlation: its entries are NaN, its kurtosis NaN.

Noise alone makes a row's kurtosis grow with its length: uncorrelated fields
give rows of ~0 with a single 1 on the diagonal, whose kurtosis is ~N (8, 45,
79, 131 at rows 10, 50, 100, 200 measured on pure noise). So a field whose
spatial SD over the mask is below ``snr_min`` times the SD noise alone would give
it (``noise_sd``, from the measured PIV noise) has no row either: NaN, counted in
``n_low_snr``.
"""

from __future__ import annotations

import numpy as np

from gelstream.errors import InputError, bad_value


def row_kurtosis(c: np.ndarray) -> np.ndarray:
    """Pearson (non-excess) kurtosis ``m4/m2^2`` of each row, NaN entries ignored.

    Parameters
    ----------
    c : numpy.ndarray
        2-D array (rows are samples) or 1-D (one row).

    Returns
    -------
    numpy.ndarray or float
        NaN for rows with fewer than 2 finite entries or zero variance.
    """
    c = np.asarray(c, dtype=np.float64)
    one = c.ndim == 1
    c2 = np.atleast_2d(c)
    fin = np.isfinite(c2)
    n = fin.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = np.where(fin, c2, 0).sum(axis=1) / n
        d = np.where(fin, c2 - mu[:, None], 0.0)
        m2 = (d**2).sum(axis=1) / n
        m4 = (d**4).sum(axis=1) / n
        k = m4 / m2**2
    scale = np.nanmax(np.abs(np.where(fin, c2, np.nan)), axis=1, initial=0.0)
    bad = (n < 2) | ~(m2 > (1e-12 * np.maximum(scale, 1e-300)) ** 2)
    k = np.where(bad, np.nan, k)
    return float(k[0]) if one else k


def normalise_row(a: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray | None, int]:
    """Centre and scale a field to unit norm over the mask.

    Returns
    -------
    row : numpy.ndarray or None
        float32 1-D row over the mask (None for zero variance or no finite entry).
    n_filled : int
        Non-finite entries inside the mask replaced by the mean.
    """
    a = np.asarray(a, dtype=np.float64)
    vals = a[mask] if mask is not None else a.ravel()
    fin = np.isfinite(vals)
    n_filled = int((~fin).sum())
    if not fin.any():
        return None, n_filled
    d = np.where(fin, vals - vals[fin].mean(), 0.0)
    norm = np.sqrt((d * d).sum())
    scale = np.abs(vals[fin]).max()
    if not norm > 1e-12 * max(scale, 1e-300) * np.sqrt(fin.sum()):
        return None, n_filled
    return (d / norm).astype(np.float32), n_filled


def correlation_matrix(fields: list[np.ndarray], *, mask: np.ndarray | None = None) -> np.ndarray:
    """Full correlation matrix of a list of fields (the offline form).

    Parameters
    ----------
    fields : list of numpy.ndarray
        Fields of equal shape.
    mask : numpy.ndarray of bool, optional
        Common mask (default: every entry).

    Returns
    -------
    numpy.ndarray
        ``(N, N)``; rows/columns of zero-variance fields are NaN.
    """
    rows = [normalise_row(f, mask)[0] for f in fields]
    n = len(rows)
    m = next((len(r) for r in rows if r is not None), 0)
    R = np.stack([r if r is not None else np.full(m, np.nan, np.float32) for r in rows]) if n else np.zeros((0, 0))
    C = (R.astype(np.float64) @ R.T.astype(np.float64)) if n else np.zeros((0, 0))
    ok = np.array([r is not None for r in rows])
    if n:
        np.fill_diagonal(C, np.where(ok, 1.0, np.nan))
    return C


class CorrelationHistory:
    """Incremental correlation matrix over a bounded history of frames.

    Parameters
    ----------
    history_frames : int
        Rows kept (the oldest is dropped beyond this).
    mask : numpy.ndarray of bool, optional
        Common mask of the windows correlated (default: every window of the first field).
    """

    def __init__(self, *, history_frames: int = 500, mask: np.ndarray | None = None) -> None:
        if not (isinstance(history_frames, (int, np.integer)) and history_frames >= 2):
            raise bad_value("history_frames", history_frames, "keep at least 2 frames of history")
        self.history_frames = int(history_frames)
        self.mask = None if mask is None else np.asarray(mask, bool)
        self._rows: np.ndarray | None = None
        self._ok = np.zeros(self.history_frames, bool)
        self._C = np.full((self.history_frames, self.history_frames), np.nan)
        self._frames = np.full(self.history_frames, -1, np.int64)
        self.n_added = 0
        self.n_filled = 0
        self.n_zero_variance = 0
        self.n_low_snr = 0
        self._shape: tuple[int, ...] | None = None

    def add(self, field: np.ndarray, *, frame: int | None = None, noise_sd: float | None = None,
            snr_min: float = 0.0) -> float:
        """Add the newest field; return the kurtosis of its causal row (NaN if undefined).

        Parameters
        ----------
        field : numpy.ndarray
            The strain field (one grid per run).
        frame : int, optional
            Its frame index (default: the count of fields added).
        noise_sd : float, optional
            SD of this field from noise alone; with ``snr_min > 0`` a field whose spatial SD over
            the mask is below ``snr_min * noise_sd`` gives a NaN row (counted in ``n_low_snr``); a
            non-finite ``noise_sd`` (noise not measurable) is not checked.
        snr_min : float
            Signal-to-noise threshold (0: no check).

        Raises
        ------
        InputError
            If the field's shape differs from the first one's.
        """
        field = np.asarray(field)
        if self._shape is None:
            self._shape = field.shape
            if self.mask is None:
                self.mask = np.ones(field.shape, bool)
            elif self.mask.shape != field.shape:
                raise InputError(f"mask shape {self.mask.shape} differs from field shape {field.shape}")
            m = int(self.mask.sum())
            self._rows = np.zeros((self.history_frames, m), np.float32)
        elif field.shape != self._shape:
            raise InputError(f"strain field shape {field.shape} differs from the first {self._shape}: keep one grid")
        row, filled = normalise_row(field, self.mask)
        self.n_filled += filled
        low_snr = False
        if row is not None and snr_min > 0 and noise_sd is not None:
            vals = field[self.mask]
            sd = float(np.nanstd(vals)) if np.isfinite(vals).any() else 0.0
            low_snr = bool(np.isfinite(noise_sd) and sd < snr_min * noise_sd)  # unknown noise: not checked
        slot = self.n_added % self.history_frames
        self._frames[slot] = self.n_added if frame is None else frame
        self.n_added += 1
        self._C[slot, :] = np.nan
        self._C[:, slot] = np.nan
        if row is None or low_snr:
            self._ok[slot] = False
            if row is None:
                self.n_zero_variance += 1
            else:
                self.n_low_snr += 1
            return float("nan")
        self._rows[slot] = row
        self._ok[slot] = True
        n_used = min(self.n_added, self.history_frames)  # slots 0..n_used-1 hold rows (the ring fills in order)
        idx = np.flatnonzero(self._ok[:n_used])
        c = (self._rows[:n_used] @ row)[idx]  # a view, no fancy-index copy of the history
        self._C[slot, idx] = c
        self._C[idx, slot] = c
        self._C[slot, slot] = 1.0
        return row_kurtosis(self._C[slot, self._filled_slots()])

    def _filled_slots(self) -> np.ndarray:
        n = min(self.n_added, self.history_frames)
        start = self.n_added - n
        return np.arange(start, self.n_added) % self.history_frames

    def matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """The full (offline) matrix of the frames in the history, oldest first.

        Returns
        -------
        C : numpy.ndarray
            ``(n, n)`` correlations (NaN rows for zero-variance fields).
        frames : numpy.ndarray
            Frame indices of the rows.
        """
        s = self._filled_slots()
        return self._C[np.ix_(s, s)].copy(), self._frames[s].copy()

    def offline_kurtosis(self) -> tuple[np.ndarray, np.ndarray]:
        """Kurtosis of every full row of `matrix` and the frames of the rows."""
        C, frames = self.matrix()
        return (row_kurtosis(C) if len(C) else np.zeros(0)), frames
