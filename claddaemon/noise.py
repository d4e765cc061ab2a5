"""Reproducible measurement noise.

A session's noise stream is a function of (seed, patient id, monitor sample
period T_y) only: any single session can be re-run alone, the daemon's
simulated monitor draws exactly the numbers the study engine used, and all
controller designs see the same noise (common random numbers).  The noise
intensity V only scales the stream.
"""

from __future__ import annotations

import functools
import hashlib

import numpy as np

_BLOCK = 4096


def measurement_variance(V: float, T_sample: float, noise_model: str = "continuous") -> float:
    """Variance of one monitor sample for noise intensity V and sample period T (min)."""
    if noise_model == "continuous":
        return V / T_sample
    if noise_model == "sampled":
        return V
    raise ValueError(f"noise_model must be 'continuous' or 'sampled', not {noise_model!r}")


def _key(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def _words(n: int) -> list[int]:
    """An int >= 0 as the 32-bit words SeedSequence reads it as, least significant first (0: one word)."""
    out = [n & 0xFFFFFFFF]
    n >>= 32
    while n:
        out.append(n & 0xFFFFFFFF)
        n >>= 32
    return out


@functools.lru_cache(maxsize=16)
def _ty_words(Ty_s: float) -> tuple[int, ...]:
    return tuple(_words(_key(repr(Ty_s))))


def session_entropy(seed: int, patient_id: str, Ty_s: float) -> list[int]:
    """The 32-bit entropy words of one session's stream: those SeedSequence(entropy=seed, spawn_key=(key(patient
    id), key(T_y))) assembles (the seed's, zero-padded to its pool of 4, then the keys'; tests/test_noise_stream.py)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"a noise seed is a whole number >= 0, not {seed}")
    run = _words(seed)
    return run + [0] * (4 - len(run)) + _words(_key(str(patient_id))) + list(_ty_words(float(Ty_s)))


def session_seed(seed: int, patient_id: str, Ty_s: float) -> np.random.SeedSequence:
    """The SeedSequence of one session's noise stream, from its session_entropy (the same pool as the spawn_key
    form's, 3x faster to make)."""
    return np.random.SeedSequence(entropy=np.array(session_entropy(seed, patient_id, Ty_s), dtype=np.uint32))


def stream_bit_generator(seed: int, patient_id: str, Ty_s: float) -> np.random.PCG64:
    """The PCG64 bit generator of one session's noise stream (NoiseStream's normals are numpy's from it)."""
    return np.random.PCG64(session_seed(seed, patient_id, Ty_s))


class NoiseStream:
    """Standard normal draws indexed by monitor sample number j = 0, 1, ...  (The study engine draws the
    same bits faster: study/normals.py.)"""

    def __init__(self, seed: int, patient_id: str, Ty_s: float):
        self._rng = np.random.Generator(stream_bit_generator(seed, patient_id, Ty_s))
        self._buf = np.empty(0)

    def draws(self, n: int) -> np.ndarray:
        """The first n draws of the stream.  A fresh stream draws exactly n (the study's one call per
        patient); the generator's normals are sequential, so they are the numbers the blocks give."""
        if self._buf.size == 0 and n > 0:
            self._buf = self._rng.standard_normal(n)
        self._extend(n)
        return self._buf[:n].copy()

    def __getitem__(self, j: int) -> float:
        self._extend(j + 1)
        return float(self._buf[j])

    def _extend(self, n: int) -> None:
        while self._buf.size < n:
            self._buf = np.concatenate([self._buf, self._rng.standard_normal(_BLOCK)])
