"""The kernel's medians after issue #27's shared work: the (h-1)-th order statistic taken from the h-th's radix
bucket when it is there (found) and by a pass when it is not, both np.median exactly; one NaN scan for the
three medians of a lane's metrics."""

from __future__ import annotations

import numpy as np
import pytest

from claddaemon.metrics import METRICS, lane_metrics
from claddaemon.study import kernel_check, kernel_metrics

def _scratch(n):
    return np.empty((2, n), np.uint64), np.empty(kernel_metrics._RADIX, np.int64)


def test_lower_middle_from_the_bucket_and_from_the_fallback_pass():
    rng = np.random.default_rng(3)
    inside = np.concatenate([np.full(3299, 1.0), np.full(3301, 1.5)])  # the h-th and the (h-1)-th: one bucket
    dense = 50.0 + rng.standard_normal(6600)  # found or not by the data: the values are what is checked
    split = np.concatenate([np.full(3300, 1.0), np.full(3300, 2.0)])  # the h-th is its bucket's first
    sparse = np.abs(rng.standard_normal(6600) * 5.0)  # |pe|: the second pass leaves the h-th alone
    ties = np.concatenate([np.full(3300, -0.0), np.full(3300, 0.0)])
    for a, found_expected in ((inside, True), (split, False), (sparse, None), (ties, None), (dense, None),
                              (rng.standard_normal(60), True)):  # <= 64 elements: no pass, all sorted
        rs, hist = _scratch(a.size)
        hi, lo, found = kernel_metrics._kth_prev(a, a.size // 2, rs, hist)
        s = np.sort(a)
        assert found_expected is None or found == found_expected
        assert hi == s[a.size // 2] and (not found or lo == s[a.size // 2 - 1])
        assert kernel_check.median(a, rs, hist) == np.median(a)
        assert kernel_check.median_finite(a, rs, hist) == np.median(a)


def _window(T, k0):
    th = np.arange(k0, T) * 5.0 / 3600.0  # 5-s ticks, in h
    return th - th.mean()


def _fused_and_numpy(Y, U, ysp, k0):
    """The kernels' fused metrics and metrics.lane_metrics of lanes-first Y, U (n, ticks)."""
    T = Y.shape[1]
    M = kernel_check.fused_metrics(np.ascontiguousarray(Y.T), np.ascontiguousarray(U.T), ysp, k0, _window(T, k0))
    w = np.arange(T) >= k0
    return M, lane_metrics(np.arange(T) * 5.0 / 60.0, Y, ysp, U, w)


def test_fused_metrics_nan_marker_gives_nan_medians_and_keeps_the_rest():
    T, k0 = 400, 100
    rng = np.random.default_rng(4)
    ysp = np.full(T, 0.5)
    y = 0.5 + 0.02 * rng.standard_normal(T)
    Y = np.stack([y, y, y])
    Y[1, k0 + 7] = np.nan
    U = np.tile(rng.uniform(0, 5, T), (3, 1))
    M, ref = _fused_and_numpy(Y, U, ysp, k0)
    pe = (y[k0:] - 0.5) * 100.0 / 0.5
    assert M[0, 0] == np.median(np.abs(pe)) and M[0, 1] == np.median(pe)
    assert M[0, 5] == np.median(np.abs(pe - np.median(pe)))
    assert np.isnan(M[1, [0, 1, 3, 4, 5]]).all()
    assert np.array_equal(M[2], M[0])  # the NaN lane in the block changes nothing in the others
    assert M[1, 2] == M[0, 2] and np.isclose(M[1, 2], ref["uavg"][1], rtol=1e-12)  # u_avg does not see the marker


def _hard_lanes(T, k0, rng):
    """Marker traces (n, T) whose PE windows take every path of the binned medians."""
    m = T - k0
    ysp = np.where(np.arange(T) < T // 2, 0.5, 0.6)  # a set-point step inside the window
    sp = ysp[k0:]
    lanes = [0.5 + s * rng.standard_normal(T) for s in (1e-9, 1e-6, 1e-3, 0.02, 0.3)]
    def from_pe(pe):  # a lane whose PE is (about) pe
        y = np.full(T, 0.5)
        y[k0:] = sp * (1.0 + pe / 100.0)
        return y
    lanes += [
        np.full(T, 0.5) * np.where(np.arange(T) < T // 2, 1.0, 1.2),  # y = y_sp: every PE 0 (ties)
        from_pe(rng.integers(-3, 4, m).astype(float)),  # many ties
        from_pe(np.where(np.arange(m) < m // 2, -1e3, 1.0) + 1e-3 * rng.standard_normal(m)),  # the middle two
        from_pe(np.where(np.arange(m) < 3, -1.0, 1.0 + rng.uniform(0, 1 / 128, m))),  # one bin: > _SORT_MAX collected
        from_pe(1.0 + rng.uniform(0, 1e-13, m)),  # one sign, within a few ulps of its mean: > _SORT_MAX as well
        from_pe(np.concatenate([rng.uniform(-50, -40, m // 2), rng.uniform(200, 300, m - m // 2)])),  # a gap
        from_pe(2.0 ** rng.integers(-30, 20, m) * rng.choice([-1.0, 1.0], m)),  # powers of two, both clamps
        from_pe(np.where(rng.random(m) < 0.1, np.inf, rng.standard_normal(m))),  # infinite PE
        from_pe(rng.standard_normal(m) * 1e-10),  # below 2^-24: the bins next to zero
    ]
    return np.stack(lanes), ysp


@pytest.mark.parametrize("T", [700, 701])  # even and odd windows
def test_fused_metrics_equal_the_numpy_definitions_on_hard_lanes(T):
    rng = np.random.default_rng(T)
    k0 = 60
    Y, ysp = _hard_lanes(T, k0, rng)
    Y = np.concatenate([Y, Y[:8] + 1e-4])  # more lanes than one block, the last block partial
    assert Y.shape[0] % kernel_metrics.LB != 0
    U = rng.uniform(0, 8, Y.shape)
    M, ref = _fused_and_numpy(Y, U, ysp, k0)
    for i, name in enumerate(METRICS):
        if name in ("uavg", "divergence"):  # sums: in tick order here, pairwise / einsum in numpy
            np.testing.assert_allclose(M[:, i], ref[name], rtol=1e-12, atol=1e-12, err_msg=name)
        else:  # the medians and the band count: exactly
            assert np.array_equal(M[:, i], ref[name]), (name, np.flatnonzero(M[:, i] != ref[name]))
    alone = [kernel_check.fused_metrics(np.ascontiguousarray(Y[j:j + 1].T), np.ascontiguousarray(U[j:j + 1].T), ysp,
                                  k0, _window(T, k0))[0] for j in (0, 9, Y.shape[0] - 1)]
    assert np.array_equal(np.stack(alone), M[[0, 9, Y.shape[0] - 1]])  # a lane's row is its own, whatever its block


@pytest.mark.parametrize("top", [1e-3, 1.0, 512.0, 2.0 ** 16, 1e300])  # the top binade: the offset (the kernels: 512)
def test_bins_order_as_the_values_do_and_hold_their_edges(top):
    rng = np.random.default_rng(8)
    edges = np.ldexp(1.0 + np.arange(2 ** kernel_metrics._MB) / 2 ** kernel_metrics._MB, rng.integers(-26, 18, 2 ** kernel_metrics._MB))
    edges = np.concatenate([edges, np.nextafter(edges, 0.0)])  # each bin's first value and the one before
    x = np.sort(np.concatenate([rng.standard_normal(1000) * 10.0 ** rng.integers(-12, 9, 1000), edges, -edges,
                                [0.0, np.inf, -np.inf, 2.0 ** -24, 2.0 ** 16, 1.0, -1.0]]))
    qlo = kernel_metrics._qlo(top)
    zero = np.array([-0.0, 0.0]).view(np.uint64)  # equal values, so either order: -0 just below +0
    assert (kernel_metrics._signed_bin(zero[0], qlo), kernel_metrics._signed_bin(zero[1], qlo)) == (kernel_metrics._NQ - 1, kernel_metrics._NQ)
    sb = np.array([kernel_metrics._signed_bin(b, qlo) for b in x.view(np.uint64)])
    mb = np.array([kernel_metrics._mag_bin(b, qlo) for b in np.abs(x).view(np.uint64)])
    assert (np.diff(sb) >= 0).all() and sb.min() == 0 and sb.max() == 2 * kernel_metrics._NQ - 1
    assert (np.diff(mb[np.argsort(np.abs(x), kind="stable")]) >= 0).all() and mb.max() == kernel_metrics._NQ - 1
    top_bin = kernel_metrics._mag_bin(np.float64(top).view(np.uint64), qlo)
    assert top_bin >= kernel_metrics._NQ - 2 ** kernel_metrics._MB  # in the top binade, and half of it one binade below
    assert kernel_metrics._mag_bin(np.float64(top / 2).view(np.uint64), qlo) == top_bin - 2 ** kernel_metrics._MB
    for xi, s, q in zip(x, sb, mb):  # each value lies in its bin's key range, |x| in its magnitude range
        lo, hi = kernel_metrics._key_range(s, s, qlo)
        assert lo <= kernel_metrics._order_key(np.float64(xi).view(np.uint64)) <= hi, xi
        lo, hi = kernel_metrics._mag_range(q, q, qlo)
        assert lo <= np.float64(abs(xi)).view(np.uint64) <= hi, xi


@pytest.mark.parametrize("T", [510, 511])
def test_fused_medians_on_bin_edges(T):
    """PE values that are bin edges exactly (y - 0.5 = +-2^(k-10): PE = +-25 2^(k-7) = +-1.5625 2^(k-3))."""
    rng = np.random.default_rng(T)
    k0 = 10
    ysp = np.full(T, 0.5)
    Y = 0.5 + rng.choice([-1.0, 1.0], (20, T)) * np.ldexp(1.0, rng.integers(-10, -3, (20, T)))
    Y[10:, :] = np.abs(Y[10:, :] - 0.5) + 0.5  # one sign only: |PE|'s and PE's bins alike
    U = np.ones_like(Y)
    M, ref = _fused_and_numpy(Y, U, ysp, k0)
    pe = (Y[:, k0:] - 0.5) * 100.0 / 0.5
    assert np.array_equal(pe, np.ldexp(1.5625, np.frexp(pe)[1] - 1) * np.sign(pe))  # edges indeed
    for name in ("mdpe", "mdape", "wobble"):
        assert np.array_equal(M[:, METRICS.index(name)], ref[name]), name


def test_rank_zero_has_no_lower_neighbour():
    hi, lo, found = kernel_metrics._kth_prev(np.array([5.0, 1.0, 3.0]), 0, *_scratch(3))
    assert (hi, lo, found) == (1.0, 1.0, False)


def test_select_gives_the_kth_and_orders_around_it():
    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 16, 17, 18, 40, 96, 500):
        for a in (rng.integers(0, 2 ** 63, n, dtype=np.uint64), rng.integers(0, 3, n).astype(np.uint64),  # ties
                  np.arange(n, dtype=np.uint64), np.arange(n, dtype=np.uint64)[::-1].copy(), np.zeros(n, np.uint64)):
            s = np.sort(a)
            for k in {0, n // 2, n - 1, int(rng.integers(0, n))}:
                b = a.copy()
                x = kernel_metrics._select(b, n, k)
                assert x == s[k] and b[k] == x and (b[:k] <= x).all() and (b[k + 1:] >= x).all()
                assert np.array_equal(np.sort(b), s)  # a permutation
                assert kernel_metrics._below(b, k, np.uint64(x)) == (s[k - 1] if k > 0 else x)  # (uint64, as in the kernels)


def test_bin_edges_are_the_floats_of_the_key_ranges():
    s = np.arange(2 * kernel_metrics._NQ)
    ends = np.array([[kernel_metrics._edge(np.uint64(k)) for k in kernel_metrics._key_range(q, q, kernel_metrics._QLO)] for q in s])
    fast = np.array([[kernel_metrics._lo_edge(q), kernel_metrics._hi_edge(q)] for q in s])
    assert np.array_equal(ends.view(np.uint64), fast.view(np.uint64))  # bit for bit, -0.0 and the infinities too
    assert fast[0, 0] == -np.inf and fast[-1, 1] == np.inf and (fast[1:, 0] > fast[:-1, 1]).sum() == s.size - 2  # (-0, +0)


def _folded_hist(x):
    """x's _signed_bin histogram with its upper half folded to |x|'s, as _block_medians hands it to _dev_bracket."""
    nq = kernel_metrics._NQ
    hs = np.bincount([kernel_metrics._signed_bin(b, kernel_metrics._QLO) for b in x.view(np.uint64)], minlength=2 * nq)
    hs = hs.astype(np.int32)
    hs[nq:] += hs[:nq][::-1].copy()
    return hs


@pytest.mark.parametrize("m", [600, 601])
def test_dev_bracket_from_the_abs_median_bins_holds_the_deviation_median(m):
    """The walk starts from c0 +- (alo - |c0|) (alo: |x|'s median bins' lower edge) or, when that is <= 0, from c0's
    own bin; either way at most h - two deviations lie below lo and more than h at or below hi."""
    rng = np.random.default_rng(m)
    nq, h, two = kernel_metrics._NQ, m // 2, m % 2 == 0
    starts = set()
    for x in (rng.standard_normal(m) * 0.5 + 0.07, rng.standard_normal(m) * 0.3 - 1.5, np.abs(rng.standard_normal(m)),
              np.full(m, 0.25), rng.integers(-3, 4, m).astype(float), 2.0 ** rng.integers(-20, 8, m) * rng.choice([-1.0, 1.0], m)):
        c0 = np.median(x)
        hs = _folded_hist(x)
        q = kernel_metrics._bucket(hs[nq:], nq, h, two)[0]
        alo = np.uint64(kernel_metrics._mag_range(q, q, kernel_metrics._QLO)[0]).view(np.float64)
        assert (np.abs(x) < alo).sum() <= h - two
        starts.add(alo > abs(c0))
        d = np.abs(x - c0)
        kk = h - 1 if two else h  # t0: the values of ranks qi + 1..qi + kk lie within it of c0, as _block_medians has it
        qi = (m - kk - 1) // 2
        hx = np.bincount([kernel_metrics._signed_bin(b, kernel_metrics._QLO) for b in x.view(np.uint64)], minlength=2 * nq)
        bi, bj = (kernel_metrics._bucket(hx.astype(np.int32), 2 * nq, r, False)[0] for r in (qi, qi + kk + 1))
        t0 = min(c0 - kernel_metrics._hi_edge(bi), kernel_metrics._lo_edge(bj) - c0)
        assert (d < t0).sum() <= h - two
        for a, t in ((alo, 0.0), (0.0, 0.0), (0.0, t0), (alo, t0)):  # (0: the walk from c0's bin)
            lo, hi = kernel_metrics._dev_bracket(hs, c0, h, two, a, t)
            assert (d < lo).sum() <= h - two and (d <= hi).sum() > h and lo <= np.median(d) <= hi, (a, t, lo, hi)
            starts.add(("t0", t0 > max(alo - abs(c0), 0.0)))
    assert starts >= {True, False, ("t0", True)}  # every start taken


def test_bucket_scan_by_groups_finds_the_bins_of_the_kth():
    """_bucket's group sums then bins: lo..hi the k-th's bin (and the (k-1)-th's nearest non-empty one below, if two),
    below the count before lo, at group edges, with empty groups and a tail shorter than a group."""
    rng = np.random.default_rng(5)
    g = kernel_metrics._SCAN
    for nbin in (g, 3 * g, 5 * g + 7, 1280):
        for hist in (rng.integers(0, 3, nbin).astype(np.int32), np.where(rng.random(nbin) < 0.05, 4, 0).astype(np.int32)):
            hist[0] += 1  # (not all empty)
            cum = np.cumsum(hist)
            for k in {0, int(cum[-1]) - 1, int(cum[min(g, nbin) - 1]), int(cum[min(g, nbin) - 1]) - 1, int(rng.integers(cum[-1]))} - {int(cum[-1])}:
                for two in (False, True):  # (k = 0 and two, no (k-1)-th: the k-th's bin alone, never below bin 0)
                    lo, hi, below = kernel_metrics._bucket(hist, nbin, k, two)
                    assert hi == np.searchsorted(cum, k, side="right")  # the k-th's bin
                    if two and k > 0 and cum[hi] - hist[hi] == k:  # the (k-1)-th: in the nearest non-empty bin below
                        assert hist[lo] > 0 and not hist[lo + 1:hi].any()
                    else:
                        assert lo == hi
                    assert below == cum[lo] - hist[lo]
                    for k1 in {0, k // 2, k}:  # the same from a smaller rank's group (_block_medians' one scan)
                        gk, ck = kernel_metrics._bucket_from(hist, nbin, k1, False, 0, 0)[3:]
                        assert gk % g == 0 and ck == cum[gk - 1] * (gk > 0) <= k1
                        assert kernel_metrics._bucket_from(hist, nbin, k, two, gk, ck)[:3] == (lo, hi, below)


def _one_sign_lanes(T, k0, rng):
    """Marker traces (n, T) whose PE windows have one sign (binned as PE - their mean; |PE|'s median is |MDPE|),
    among lanes of both signs in the same blocks."""
    m = T - k0
    ysp = np.full(T, 0.5)
    def from_pe(pe):
        y = np.full(T, 0.5)
        y[k0:] = 0.5 * (1.0 + pe / 100.0)
        return y
    z = rng.standard_normal(m)
    return np.stack([
        from_pe(-4.0 + 0.5 * z), from_pe(3.0 + 0.5 * z), from_pe(-2.5 + 0.5 * np.abs(z)),  # offsets, as LQG's
        from_pe(0.07 + 2.5 * z),  # both signs (c = 0)
        from_pe(np.maximum(0.0, z)),  # +0.0 in half the ticks: one sign, the median 0 or next to it
        from_pe(np.minimum(0.0, z)),  # -z's zeros are +0.0: both sign bits (c = 0)
        from_pe(np.where(rng.random(m) < 0.1, np.inf, 1.0 + np.abs(z))),  # an infinite mean: c = 0, still one sign
        from_pe(np.where(rng.random(m) < 0.6, -7.0, -7.0 - np.abs(z))),  # ties at the median
        from_pe(-2.0 ** rng.integers(-30, 9, m)),  # powers of two, both clamps of x - c
        from_pe(np.full(m, -3.0)),  # constant: every x - c = +0 or one value
        0.5 + 1e-3 * rng.standard_normal(T),  # both signs
        from_pe(1e-300 * (1.0 + np.abs(z))),  # subnormal-scale mean
    ]), ysp


@pytest.mark.parametrize("T", [700, 701])  # even and odd windows
def test_one_sign_lanes_take_offset_bins_and_equal_the_numpy_definitions(T):
    rng = np.random.default_rng(T + 1)
    k0 = 100
    Y, ysp = _one_sign_lanes(T, k0, rng)
    Y = np.concatenate([Y, Y[::-1], Y[:3] * (1.0 + 1e-9)])  # two blocks and a part, in other lane orders
    U = rng.uniform(0, 8, Y.shape)
    M, ref = _fused_and_numpy(Y, U, ysp, k0)
    for name in ("mdpe", "mdape", "wobble", "time_in_band"):
        i = METRICS.index(name)
        assert np.array_equal(M[:, i], ref[name]), (name, np.flatnonzero(M[:, i] != ref[name]))
    np.testing.assert_allclose(M[:, METRICS.index("divergence")], ref["divergence"], rtol=1e-12, atol=1e-12)


def test_offset_bins_hold_few_values_at_the_medians():
    """An offset lane (PE -4 +- 0.5 %, 600 ticks) binned as PE - its mean: the median's bins and the |PE - MDPE|
    bracket hold a few values (PE's own bins there held 28-44 in the paper's LQG lanes); lanes about 0 too."""
    T, k0 = 720, 120
    rng = np.random.default_rng(9)
    pe = np.stack([o + s * rng.standard_normal(T - k0) for o, s in [(-4.0, 0.5)] * 8 + [(-0.2, 0.8), (0.07, 2.5)] * 4],
                  axis=1)  # (and lanes of both signs about 0, as ILQG's and PID's: c = 0, the bracket from t0)
    V, U, ysp = np.full((T, kernel_metrics.LB), 0.5), np.ones((T, kernel_metrics.LB)), np.full(T, 0.5)
    V[k0:] = 0.5 * (1.0 + pe / 100.0)
    thc = _window(T, k0)
    S, H, C, R, K, rs, hist, st, s2 = kernel_metrics._metrics_scratch(T - k0, thc)
    M = np.empty((kernel_metrics.LB, 8))
    kernel_metrics._block_sums(V, U, kernel_metrics.LB, ysp, k0, thc, S)
    pe_k = V[k0:].copy()
    kernel_metrics._block_medians(V, U.reshape(U.size), k0, kernel_metrics.LB, S, H, C, R, K, rs, hist, M, 0)
    assert np.array_equal(M[:, 1], np.median(pe_k, axis=0)) and np.array_equal(M[:, 0], np.median(np.abs(pe_k), axis=0))
    assert np.array_equal(M[:, 5], np.median(np.abs(pe_k - M[:, 1]), axis=0))
    assert C[0].max() <= (T - k0) // 2 - 1 and C[1].max() <= 24, C  # (C: the deviations below, in the bracket)

