"""The study engine's noise draws (study/normals.py) are NoiseStream's, bit for bit."""

import numpy as np
import pytest

from claddaemon.noise import NoiseStream, session_entropy, stream_bit_generator
from claddaemon.study import kernel, normals

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="numba is not installed (a core dependency; without it "
                                                            "the study draws from NoiseStream itself)")


def test_with_numba_the_compiled_draws_are_available():
    """numba installed but its copy of numpy's ziggurat tables (numba.np.random._constants, a private module) gone
    or changed: the study silently falls back to NoiseStream, slower; this says so instead of skipping."""
    assert normals.AVAILABLE, "numba.np.random._constants' ziggurat tables not found: study/normals.py needs updating"


def test_a_sessions_draws_are_noise_streams_bit_for_bit():
    for Ty in (5.0, 10.0, 2.5):
        for k in range(120):
            pid = f"p{k}"
            n = 7201 if Ty == 5.0 else 3601
            assert np.array_equal(normals.first_draws(3, pid, Ty, n), NoiseStream(3, pid, Ty).draws(n)), (pid, Ty)


@pytest.mark.parametrize("seed", [0, 3, 2 ** 32, 2 ** 70 + 3, 2 ** 130 + 7])
def test_the_compiled_bit_generator_gives_numpys_raw_draws(seed):
    """SeedSequence's pool and state words and PCG64's steps (normals._raw) against numpy's objects, for seeds of 1-5
    words and streams of several ids and sample periods."""
    for pid, Ty in (("p0", 5.0), ("", 2.5), ("a much longer patient id 12345", 10.0), ("b0042", 5.0)):
        e = session_entropy(seed, pid, Ty)
        raw = np.empty(3000, np.uint64)
        normals._raw(np.array(e, np.uint64), len(e), raw)
        assert np.array_equal(raw, stream_bit_generator(seed, pid, Ty).random_raw(3000)), (seed, pid, Ty)


def test_stream_draws_gives_each_streams_draws_as_a_row():
    ids = [f"b{i:04d}" for i in range(40)] + ["p0"]
    got = normals.stream_draws(4, ids, 5.0, 721)
    assert got.shape == (41, 721)
    for i, pid in enumerate(ids):
        assert np.array_equal(got[i], NoiseStream(4, pid, 5.0).draws(721)), pid
    assert normals.stream_draws(4, [], 5.0, 721).shape == (0, 721)


def test_the_rejections_and_the_tail_give_numpys_numbers():
    """2e6 draws: about 14 000 rejected candidates (wedge tests) and a few hundred from the tail beyond R."""
    n = 2_000_000
    raw = stream_bit_generator(7, "tail", 5.0).random_raw(n + n // 16 + 64).view(np.int64)
    got = np.empty(n)
    used = normals._fill(raw, got, normals.KI, normals.WI, normals.FI, normals.R, normals.INV_R)
    ref = NoiseStream(7, "tail", 5.0).draws(n)
    assert used > n and np.array_equal(got, ref)
    assert np.sum(np.abs(ref) > normals.R) > 100  # the tail was drawn from


def test_too_few_raw_draws_is_reported_and_first_draws_then_uses_noise_stream(monkeypatch):
    n = 50_000
    raw = stream_bit_generator(1, "short", 5.0).random_raw(n).view(np.int64)  # no margin: some are rejected
    assert normals._fill(raw, np.empty(n), normals.KI, normals.WI, normals.FI, normals.R, normals.INV_R) == -1
    normals.first_draws(1, "warm", 5.0, 10)  # (the self-check, once)
    monkeypatch.setattr(normals, "_MARGIN", 10 ** 9)  # n + 0 + 64 raw draws: too few for 50 000
    assert np.array_equal(normals.first_draws(1, "short", 5.0, n), NoiseStream(1, "short", 5.0).draws(n))


def test_a_failed_self_check_falls_back_to_noise_stream(monkeypatch):
    wrong = normals.WI.copy()
    wrong[3] *= 1.0 + 1e-15
    monkeypatch.setattr(normals, "WI", wrong)
    monkeypatch.setattr(normals, "_checked", [])
    assert np.array_equal(normals.first_draws(2, "x", 5.0, 7201), NoiseStream(2, "x", 5.0).draws(7201))
    assert normals._checked == [False]
    assert np.array_equal(normals.first_draws(2, "y", 5.0, 7201), NoiseStream(2, "y", 5.0).draws(7201))
