"""The fused metrics' row operations (study/kernel_metrics.py: one vector of LB lanes, written as LLVM IR) against
the scalar definitions they replace, bit for bit: _pe_row (PE and the sums), _hist_row (_signed_bin's histogram of
x - c), _row_mask (_collect's key checks), _dev_row (_collect_dev's |x - c| counts and checks).  The rows hold the hard
values: +-0, +-inf, NaN of either sign, subnormals, the bins' edge floats and their neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from claddaemon.study import kernel, kernel_metrics as km

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="numba is not installed (a core dependency; the row "
                                                            "ops are LLVM IR compiled by it)")
LB = km.LB


def _rows(rng, n=400):
    """(n, LB) float64 rows: scaled normals mixed with the hard values."""
    s = np.arange(2 * km._NQ)
    edges = np.concatenate([[km._lo_edge(q) for q in s], [km._hi_edge(q) for q in s]])
    edges = edges[np.isfinite(edges)]
    hard = np.concatenate([edges, np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf),
                           [0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 5e-324, -5e-324, 2.0 ** -1022, 1e308, -1e308]])
    x = rng.standard_normal((n, LB)) * 10.0 ** rng.uniform(-12, 4, (n, LB))
    pick = rng.random((n, LB)) < 0.4
    x[pick] = rng.choice(hard, pick.sum())
    return x


def _ranges(rng, keys):
    """(lo, width) uint64 pairs per lane: from the row's own keys (so that some rows hit), zero widths and wraps."""
    lo = keys[rng.integers(0, keys.shape[0], LB), np.arange(LB)]
    w = rng.integers(0, 2 ** 62, LB, dtype=np.uint64) >> rng.integers(0, 62, LB).astype(np.uint64)
    w[::5] = 0
    lo[3] = np.uint64(2 ** 64 - 3)  # lo near the top: lo + w wraps
    return lo, w


@kernel.njit
def _pe_rows(V, U, k0, ys, tj, S):
    for j in range(k0):  # (u only)
        km._pe_row(V, U, j, 0.0, 0.0, S, False)
    for j in range(k0, V.shape[0]):
        km._pe_row(V, U, j, ys[j], tj[j], S, True)


@kernel.njit
def _hist_rows(V, c, H, off):
    for j in range(V.shape[0]):
        if off:
            km._hist_row(V, j, c, H, True)
        else:  # (c taken as 0)
            km._hist_row(V, j, c, H, False)


@kernel.njit
def _row_masks(V, c, R, out):
    for j in range(V.shape[0]):
        out[j] = km._row_mask(V, j, c, R[0], R[1], R[2], R[3])


@kernel.njit
def _dev_rows(V, c, R, cnt, out):
    for j in range(V.shape[0]):
        out[j] = km._dev_row(V, j, c, R[0], R[1], cnt)


@kernel.njit
def _scalar_bins(W, qlo):
    out = np.empty(W.shape, np.int64)
    for j in range(W.shape[0]):
        for b in range(W.shape[1]):
            out[j, b] = km._signed_bin(W[j, b], qlo)
    return out


@kernel.njit
def _scalar_keys(W):
    out = np.empty_like(W)
    for j in range(W.shape[0]):
        for b in range(W.shape[1]):
            out[j, b] = km._order_key(W[j, b])
    return out


def _bits(mask_rows, n_bits):
    return (mask_rows[:, None] >> np.arange(n_bits)) & 1


def test_pe_row_is_the_scalar_pe_and_sums_in_tick_order():
    rng = np.random.default_rng(1)
    with np.errstate(all="ignore"):  # (inf and NaN on purpose)
        y = 50.0 + 20.0 * _rows(rng)
        ys = rng.choice([50.0, 40.0, 1e-300, np.inf, 0.0], y.shape[0])
        tj = rng.standard_normal(y.shape[0])
        u, k0 = _rows(rng), 37
        V, S = y.copy(), np.zeros((6, LB))
        S[5] = 7.0  # (MDPE's row: untouched)
        _pe_rows(V, u, k0, ys, tj, S)
        pe = (y - ys[:, None]) * 100.0 / ys[:, None]
        pe[:k0] = y[:k0]  # (before the window: left as it is)
        ref, seen = np.zeros((6, LB)), np.zeros(LB, np.int64)
        ref[5] = 7.0
        for j in range(y.shape[0]):  # the same operations in the same order, one tick at a time
            ref[3] += u[j]
            if j < k0:
                continue
            a = np.abs(pe[j])
            ref[0] += a
            ref[1] += a * tj[j]
            ref[2] += np.where(a <= 10.0, 1.0, 0.0)
            seen |= np.where(np.signbit(pe[j]), km._SEEN_NEG, km._SEEN_POS) | np.where(pe[j] == pe[j], 0, km._SEEN_NAN)
    ref[4] = seen.view(np.float64)
    assert np.array_equal(V.view(np.uint64), pe.view(np.uint64))
    assert np.array_equal(S.view(np.uint64), ref.view(np.uint64)) and (seen == 7).all()


def test_pe_row_sees_one_sign_and_nan_per_lane():
    """S[4]'s bits on windows of one sign, with a +0.0 among them, and a NaN one."""
    m = 50
    pe = np.abs(np.random.default_rng(6).standard_normal((m, LB))) + 1.0
    pe[:, 1::2] *= -1.0  # (odd lanes negative)
    pe[7, 2] = pe[9, 3] = 0.0
    pe[3, 6] = np.nan
    V, S = pe + 100.0, np.zeros((6, LB))
    _pe_rows(V, np.zeros_like(pe), 0, np.full(m, 100.0), np.zeros(m), S)
    assert np.array_equal(np.signbit(V), np.signbit(pe)) and (V[7, 2], V[9, 3]) == (0.0, 0.0)
    seen = S[4].view(np.int64)
    want = np.where(np.arange(LB) % 2, km._SEEN_NEG, km._SEEN_POS)
    want[3] |= km._SEEN_POS  # (+0.0 among negatives)
    want[6] |= km._SEEN_NAN  # (a NaN's sign bit, as the division leaves it)
    want[6] |= km._SEEN_NEG if np.signbit(V[3, 6]) else 0
    assert np.array_equal(seen, want)


def _offsets(rng, V):
    """Per-lane offsets c (LB,): 0 (x's own bins), values of the lane (x - c = +0), +-0 and others."""
    c = V[rng.integers(0, V.shape[0], LB), np.arange(LB)]
    c[:4] = 0.0, -0.0, 1e-300, -2.5
    return np.where(np.isfinite(c), c, 0.7)


def test_hist_row_counts_the_signed_bins_of_x_less_c():
    rng = np.random.default_rng(2)
    V = _rows(rng)
    for c, off in ((np.zeros(LB), True), (np.zeros(LB), False), (_offsets(rng, V), True)):
        H = np.zeros((LB, 2 * km._NQ), np.int32)
        _hist_rows(V, c if off else np.ones(LB), H, off)
        with np.errstate(invalid="ignore"):
            bins = _scalar_bins((V - c).view(np.uint64), km._QLO)
        ref = np.stack([np.bincount(bins[:, b], minlength=2 * km._NQ) for b in range(LB)])
        assert np.array_equal(H, ref) and (ref[:, 0] > 0).any() and (ref[:, -1] > 0).any()  # the end bins are hit


def test_row_mask_is_the_collect_checks():
    rng = np.random.default_rng(3)
    for i in range(6):
        V = _rows(rng)
        W, c = V.view(np.uint64), np.zeros(LB) if i % 2 else _offsets(rng, V)
        with np.errstate(invalid="ignore"):
            keys, mags = _scalar_keys((V - c).view(np.uint64)), W & np.uint64(km._MAG)
        R = np.stack([*_ranges(rng, keys), *_ranges(rng, mags)])
        out = np.empty(W.shape[0], np.int64)
        _row_masks(V, c, R, out)
        got = _bits(out, 2 * LB)
        assert np.array_equal(got[:, :LB], (keys - R[0] <= R[1]).astype(np.int64))
        assert np.array_equal(got[:, LB:], (mags - R[2] <= R[3]).astype(np.int64))
        assert (out >> (2 * LB) == 0).all() and 0 < got.mean() < 1


def test_dev_row_is_the_dev_counts_and_checks():
    rng = np.random.default_rng(4)
    for _ in range(5):
        V = _rows(rng)
        c = V[rng.integers(0, V.shape[0], LB), np.arange(LB)]
        c[0], c[1] = np.nan, np.inf
        with np.errstate(invalid="ignore"):
            d = np.abs(V - c).view(np.uint64)
        R = np.stack(_ranges(rng, d))
        cnt, out = rng.integers(0, 9, LB), np.empty(V.shape[0], np.int64)
        start = cnt.copy()
        _dev_rows(V, c, R, cnt, out)
        assert np.array_equal(cnt - start, (d < R[0]).sum(axis=0))
        got = _bits(out, LB)
        assert np.array_equal(got, (d - R[0] <= R[1]).astype(np.int64)) and 0 < got.mean() < 1
        assert (out >> LB == 0).all()
