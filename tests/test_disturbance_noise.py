import numpy as np
import pytest

from emulators.disturbance import disturbance
from emulators.noise import BisNoise, Ec50Drift
from emulators.patient import PATIENTS
from emulators.simulated_patient import SimulatedPatient


def test_struys_profile_breakpoints_and_interpolation():
    d = disturbance("realistic")
    assert d(0) == 0 and d(9.9 * 60) == 0
    assert d(10 * 60) == pytest.approx(20)
    assert d(12.5 * 60) == pytest.approx(10)        # halfway from (12, 20) to (13, 0)
    assert d(26 * 60) == pytest.approx(-20)
    assert d(37.25 * 60) == pytest.approx(30)
    assert d(60 * 60) == 0                           # after (56.5, 0)


def test_simple_and_step_profiles():
    simple = disturbance("simple")
    assert simple(19 * 60) == 0 and simple(20 * 60) == pytest.approx(20)
    assert simple(35 * 60) == pytest.approx(10) and simple(55 * 60) == 0
    step = disturbance("step")
    assert step(9 * 60) == 0 and step(30 * 60) == 10
    assert disturbance("none")(1234) == 0
    with pytest.raises(ValueError, match="realistic"):
        disturbance("bogus")


def test_noise_is_seeded_band_limited_with_about_1_4_std():
    a = [BisNoise(7).sample() for _ in range(3)]
    n1, n2, n3 = BisNoise(7), BisNoise(7), BisNoise(8)
    x1 = np.array([n1.sample() for _ in range(50000)])
    x2 = np.array([n2.sample() for _ in range(50000)])
    x3 = np.array([n3.sample() for _ in range(50000)])
    assert np.array_equal(x1, x2) and not np.array_equal(x1, x3)
    assert 1.2 < x1.std() < 1.7 and abs(x1.mean()) < 0.2
    # Band-limited: neighbouring samples are strongly correlated (white noise: ~0).
    assert np.corrcoef(x1[:-1], x1[1:])[0, 1] > 0.8


def test_ec50_drift_is_seeded_and_stays_near_its_base():
    d1, d2 = Ec50Drift(6.0, seed=3), Ec50Drift(6.0, seed=3)
    s1 = np.array([d1.sample() for _ in range(20000)])
    s2 = np.array([d2.sample() for _ in range(20000)])
    assert np.array_equal(s1, s2)
    assert 0.02 < np.std(np.log(s1 / 6.0)) < 0.2 and s1.min() > 3 and s1.max() < 12


def test_simulated_patient_adds_stimulation_and_noise_to_bis():
    quiet = SimulatedPatient(PATIENTS[13])
    stimulated = SimulatedPatient(PATIENTS[13], disturbance=disturbance("step"))
    noisy = SimulatedPatient(PATIENTS[13], noise_seed=1)
    for _ in range(15 * 60):
        a, b, c = quiet.step(20.0), stimulated.step(20.0), noisy.step(20.0)
    assert b.bis_true == pytest.approx(min(100, a.bis_true + 10))
    assert c.bis_true == a.bis_true and c.bis_measured != a.bis_measured
    assert a.bis_measured == a.bis_true
