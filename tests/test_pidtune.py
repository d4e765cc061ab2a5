"""Tests for claddaemon.control.pidtune (behaviour, references, margins, errors)."""

import math

import control as ct
import numpy as np
import pytest

from claddaemon.control import pidtune as pt
from claddaemon.control.pidtune import PIDTuning, pid_loop_margins, pidtune

s = ct.tf("s")
P3 = 1 / (s + 1) ** 3  # MathWorks' reference plant


def nominal_plant(u_o=7.95):
    """Paper's nominal PK/PD plant linearised at u_o [mg/min]; time in min."""
    k10, k12, k13, k21, k31, k41 = 0.4282, 0.4005, 0.1958, 0.0664, 0.0035, 0.456
    k14 = 1e-5 * k41
    A = np.array([[-(k10 + k12 + k13 + k14), k21, k31, k41],
                  [k12, -k21, 0, 0], [k13, 0, -k31, 0], [k14, 0, 0, -k41]])
    B = np.array([[1.0], [0], [0], [0]])
    x4 = -np.linalg.solve(A, B[:, 0] * u_o)[3]
    x50, g = 6.8e-5, 3.0965
    r = x4 / x50
    dy = (g / x50) * r ** (g - 1) / (1 + r**g) ** 2
    return ct.ss(A, B, np.array([[0, 0, 0, dy]]), 0.0)


def loop_at(plant, t: PIDTuning, w):
    """L(jw) computed independently through python-control."""
    C = t.Kp + t.Ki / s + (t.Kd * s / (t.Tf * s + 1) if t.Kd else 0)
    return complex((C * plant)(1j * w)) * np.exp(-1j * w * t.delay)


# ------------------------------------------------------------------ MathWorks references

def test_reference_pi_auto():
    t = pidtune(P3, "PI")
    assert t.kind == "PI" and t.Kd == 0 and t.Tf == 0
    assert t.Kp == pytest.approx(1.14, rel=0.03)
    assert t.Ki == pytest.approx(0.454, rel=0.03)
    assert t.wc == pytest.approx(0.5205, rel=0.03)
    assert t.pm_deg == pytest.approx(60.0, abs=1e-6)


def test_reference_pidf_at_wc_1():
    t = pidtune(P3, "PIDF", 1.0)
    assert t.kind == "PIDF" and t.wc == 1.0
    assert t.Kp == pytest.approx(2.72, rel=0.05)
    assert t.Ki == pytest.approx(0.985, rel=0.05)
    assert t.Kd == pytest.approx(1.72, rel=0.05)
    assert t.pm_deg == pytest.approx(60.0, abs=1e-6)
    # Tf = Td/N, N = 10 (MathWorks' own Tf = 0.00875 is not reproduced)
    assert t.Tf == pytest.approx(t.Kd / t.Kp / 10, rel=1e-8)
    # with MathWorks' Tf imposed, the gains stay within 6 %
    u = pidtune(P3, "PIDF", 1.0, Tf=0.00875)
    for got, ref in [(u.Kp, 2.72), (u.Ki, 0.985), (u.Kd, 1.72)]:
        assert got == pytest.approx(ref, rel=0.06)


def test_reference_pi_at_wc_1_needs_lower_pm():
    with pytest.raises(ValueError, match="45.0"):
        pidtune(P3, "PI", 1.0)  # plant phase -135 deg leaves at most 45 deg
    t = pidtune(P3, "PI", 1.0, pm_deg=44.0)  # MathWorks returns PM 43.9973 here
    assert t.Kp == pytest.approx(2.83, rel=0.01)
    assert t.Ki == pytest.approx(0.0495, rel=0.02)


# ------------------------------------------------------------------ design equations

@pytest.mark.parametrize("kind,wc,delay,Tf", [
    ("PI", 0.3, 0.0, None), ("PI", 0.4, 0.2, None), ("PID", 1.0, 0.0, None),
    ("PID", 0.8, 0.1, 0.2), ("PIDF", 1.3, 0.05, None)])
def test_given_wc_meets_crossover_and_pm_exactly(kind, wc, delay, Tf):
    t = pidtune(P3, kind, wc=wc, pm_deg=55.0, delay=delay, Tf=Tf)
    L = loop_at(P3, t, wc)
    assert abs(L) == pytest.approx(1.0, abs=1e-9)
    assert 180 + math.degrees(np.angle(L)) == pytest.approx(55.0, abs=1e-7)
    assert t.wc == wc and t.pm_deg == pytest.approx(55.0, abs=1e-6)
    assert t.Kp > 0 and t.Ki > 0 and t.Kd >= 0


def test_pid_has_double_zero():
    t = pidtune(P3, "PID", 1.0)
    assert t.kind == "PID" and t.Tf == 0
    assert t.Kp**2 == pytest.approx(4 * t.Ki * t.Kd, rel=1e-9)  # Ti = 4 Td
    u = pidtune(P3, "PID", 1.0, Tf=0.3)
    assert u.kind == "PIDF"
    a, b, c = u.Kp * u.Tf + u.Kd, u.Kp + u.Ki * u.Tf, u.Ki
    assert b * b == pytest.approx(4 * a * c, rel=1e-9)


def test_auto_pm_target_met_at_chosen_wc():
    for kind in ("PI", "PID", "PIDF"):
        t = pidtune(P3, kind, pm_deg=50.0, delay=0.1)
        L = loop_at(P3, t, t.wc)
        assert abs(L) == pytest.approx(1.0, abs=1e-9)
        assert 180 + math.degrees(np.angle(L)) == pytest.approx(50.0, abs=1e-7)
        assert t.pm_deg == pytest.approx(50.0, abs=1e-6)


def test_auto_maximises_ki():
    t = pidtune(P3, "PI")
    for f in (0.9, 1.1):
        u = pidtune(P3, "PI", wc=t.wc * f)
        assert u.Ki < t.Ki


# ------------------------------------------------------------------ margins

@pytest.mark.parametrize("kind,wc", [("PI", None), ("PIDF", 1.0)])
def test_margins_match_control_stability_margins(kind, wc):
    t = pidtune(P3, kind, wc)
    gm, pm, sm, wpc, wgc, _ = ct.stability_margins(t.controller() * P3)
    assert t.pm_deg == pytest.approx(pm, abs=1e-6)
    assert t.wc == pytest.approx(wgc, rel=1e-6)
    assert t.gm_db == pytest.approx(20 * math.log10(gm), abs=1e-6)
    assert t.ms == pytest.approx(1 / sm, rel=1e-5)


def test_delay_lowers_pm_by_wc_tau():
    t = pidtune(P3, "PI")
    for tau in (0.1, 0.4):
        m = pid_loop_margins(P3, t.Kp, t.Ki, delay=tau)
        assert m["wc"] == pytest.approx(t.wc, rel=1e-9)
        assert m["pm_deg"] == pytest.approx(60.0 - math.degrees(t.wc * tau), abs=1e-6)
        assert m["stable"]
    # a large delay destabilises the same loop
    assert not pid_loop_margins(P3, t.Kp, t.Ki, delay=3.0)["stable"]


def test_stability_with_delay_matches_pade():
    t = pidtune(P3, "PIDF", 1.0)
    tau = 0.3
    num, den = ct.pade(tau, 10)
    D = ct.tf(num, den)
    for k in (0.5, 1.0, 3.0, 5.0, 8.0):
        m = pid_loop_margins(P3, k * t.Kp, k * t.Ki, k * t.Kd, t.Tf, tau)
        cl = ct.feedback(k * t.controller() * P3 * D, 1)
        assert m["stable"] == bool(np.all(cl.poles().real < 0)), k


@pytest.mark.parametrize("plant", [P3, 1 / (s - 1), 1 / (s * (s + 1)), (s + 2) / ((s + 1) * (s - 0.5))])
def test_nyquist_winding_agrees_with_poles(plant):
    sign, n_int, n_rhp, chars = pt._plant_structure(plant)
    loop = pt._Loop(plant, 0.0, sign, n_int, n_rhp, chars, [0.01, 100.0])
    for K in [(0.5, 0.1, 0, 0), (2.0, 0.5, 0, 0), (5.0, 2.0, 1.0, 0.05), (20.0, 10.0, 0.5, 0.1),
              (0.2, 0.01, 0, 0), (1.5, 3.0, 0.2, 0.02)]:
        Lw = loop.C(loop.w, *K) * loop.Fw
        assert pt._winding_stable(loop, Lw) == pt._poles_stable(loop, K), K


def test_unstable_plant():
    t = pidtune(1 / (s - 1), "PI", wc=2.0)
    cl = ct.feedback(t.controller() / (s - 1), 1)
    assert np.all(cl.poles().real < 0)
    assert t.pm_deg == pytest.approx(60.0, abs=1e-6)


# ------------------------------------------------------------------ sign, API

def test_negative_gain_plant():
    a, b = pidtune(P3, "PIDF", 1.0), pidtune(-P3, "PIDF", 1.0)
    for f in ("Kp", "Ki", "Kd"):
        assert getattr(b, f) == pytest.approx(-getattr(a, f), rel=1e-12)
    assert b.Tf == a.Tf and b.ms == pytest.approx(a.ms) and b.pm_deg == pytest.approx(a.pm_deg)
    c = pidtune(ct.ss(-P3), "PI")
    assert c.Kp < 0 and c.Ki < 0 and c.Kd == 0.0


def test_as_dict_and_controller():
    t = pidtune(ct.ss(P3), "PI")
    d = t.as_dict()
    assert set(["kind", "Kp", "Ki", "Kd", "Tf", "wc", "pm_deg", "gm_db", "ms"]) <= set(d)
    assert PIDTuning(**d) == t
    assert isinstance(t.controller(), ct.TransferFunction)


# ------------------------------------------------------------------ errors

def test_errors():
    mimo = ct.ss(-np.eye(2), np.eye(2), np.eye(2), 0)
    with pytest.raises(ValueError, match="SISO"):
        pidtune(mimo)
    with pytest.raises(ValueError, match="continuous"):
        pidtune(ct.c2d(P3, 0.1))
    with pytest.raises(TypeError):
        pidtune(np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="kind"):
        pidtune(P3, "PD")
    with pytest.raises(ValueError, match="Tf"):
        pidtune(P3, "PI", Tf=0.1)
    with pytest.raises(ValueError):
        pidtune(P3, "PI", wc=-1.0)
    with pytest.raises(ValueError, match="no crossover"):
        pidtune(P3, "PI", ms_max=1.05)
    with pytest.raises(ValueError, match="zero at s = 0"):
        pidtune(s / (s + 1) ** 2)
    with pytest.raises(ValueError, match="cannot reach"):
        pidtune(P3, "PID", wc=1.0, Tf=5.0)


# ------------------------------------------------------------------ paper's nominal plant

@pytest.mark.parametrize("Tu_s", [5, 10])
def test_nominal_plant_lands_in_ms_band(Tu_s):
    """docs/pidtune.md: Ms 1.3-1.4 with the Tu/2 hold in the loop tracks well at both Tu."""
    Tu = Tu_s / 60.0
    P = nominal_plant()
    assert float(P.C[0, 3]) == pytest.approx(681.6, rel=1e-3)
    t = pidtune(P, "PID", delay=Tu / 2, Tf=5 * Tu)
    assert t.kind == "PIDF" and t.Tf == 5 * Tu and t.delay == Tu / 2
    assert 1.3 <= t.ms <= 1.4
    assert t.pm_deg == pytest.approx(60.0, abs=1e-6)
    assert t.gm_db > 24.0  # the sigmoid slope at y_sp = 0.64 is 12.8x (22 dB) the design one
    assert t.wc * t.Tf <= 0.5 + 1e-9
    assert t.Kp > 0 and t.Ki > 0 and t.Kd > 0
