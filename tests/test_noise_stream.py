"""The noise stream (noise.NoiseStream) gives the same numbers however it is drawn: one call of n (the
study), sample by sample (the daemon's monitor), or both, as the 4096-blocks it was first drawn in."""

import numpy as np
import pytest

from claddaemon.noise import NoiseStream, session_seed


def _blocks(seed, pid, ty, n):
    """The stream as first defined: blocks of 4096 standard normals from its SeedSequence."""
    g = np.random.Generator(np.random.PCG64(session_seed(seed, pid, ty)))
    out = np.concatenate([g.standard_normal(4096) for _ in range(n // 4096 + 1)])
    return out[:n]


@pytest.mark.parametrize("n", [1, 721, 4096, 4097, 9000])
def test_draws_equal_the_block_stream_bitwise(n):
    want = _blocks(3, "p7", 5.0, n + 5000)
    s = NoiseStream(3, "p7", 5.0)
    assert np.array_equal(s.draws(n), want[:n])
    assert np.array_equal(s.draws(n + 5000), want)  # extended after the first call
    assert s[n + 4321] == want[n + 4321]
    one = NoiseStream(3, "p7", 5.0)
    assert [one[j] for j in range(50)] == want[:50].tolist()  # sample by sample
    assert np.array_equal(one.draws(n), want[:n])


@pytest.mark.parametrize("seed", [0, 3, 2 ** 32 - 1, 2 ** 32, 2 ** 96 + 5, 2 ** 130 + 1])
def test_session_seed_is_the_seed_sequence_of_the_seed_and_the_two_keys(seed, monkeypatch):
    """session_seed is built from the entropy words SeedSequence(entropy=seed, spawn_key=(key(id), key(T_y)))
    assembles: the same pool and states; also for keys of one word or zero (a 64-bit key below 2^32)."""
    from claddaemon import noise

    def check(pid, ty):
        ref = np.random.SeedSequence(entropy=seed, spawn_key=(noise._key(pid), noise._key(repr(ty))))
        got = session_seed(seed, pid, ty)
        assert np.array_equal(got.pool, ref.pool) and np.array_equal(got.generate_state(8), ref.generate_state(8))

    for pid, ty in (("p7", 5.0), ("b0001", 2.5), ("", 10.0)):
        check(pid, ty)
    key = noise._key
    for k in (0, 1, 2 ** 32 - 1, 2 ** 32, 2 ** 64 - 1):
        monkeypatch.setattr(noise, "_key", lambda text, k=k: k if text == "short" else key(text))
        check("short", 5.0)
    with pytest.raises(ValueError):
        session_seed(-1, "p", 5.0)

def test_the_streams_first_draws_are_pinned():
    """The stream's definition does not move (values from 2026-12-22, numpy 2.x)."""
    assert NoiseStream(3, "p7", 5.0).draws(3).tolist() == [0.7317791846269177, 1.05646254864245, 0.7254444949260016]
    assert NoiseStream(0, "b0001", 5.0).draws(3).tolist() == [-0.06775064271331575, -0.04049984005171712,
                                                               1.3270983798585347]
    assert NoiseStream(12345678901234567890, "x", 2.5).draws(3).tolist() == [0.1626156071949038, -1.2783590231379465,
                                                                             -2.106540005286579]
