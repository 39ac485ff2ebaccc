"""The control algorithms (controller/algorithms.py, amcnfc.py, pid.py) in
closed loop with the patient model, in process (issue 5, "Must be true")."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.algorithms import ALGORITHMS, AMCNFC, AMCNFCSettings, PID, make_algorithm
from controller.amcnfc import memberships
from emulators.disturbance import disturbance
from emulators.patient import NOMINAL_PATIENT, PATIENTS, PatientModel
from emulators.simulated_patient import SimulatedPatient

NAMES = sorted(ALGORITHMS)
INDUCTION_S = 15 * 60


def closed_loop(alg, patient_number: int, duration_s: int, every_s: int = 1):
    """Each second the patient advances; every `every_s` seconds the algorithm
    gets the BIS and its rate is held until the next sample."""
    model = PatientModel(PATIENTS[patient_number])
    bis, rate = model.bis, 0.0
    bis_seen, rates = [], []
    for t in range(duration_s):
        if t % every_s == 0:
            rate = alg.update(bis, float(t))
        bis = model.step(rate)
        bis_seen.append(bis)
        rates.append(rate)
    return np.array(bis_seen), np.array(rates)


# --- the sign of the AMCNFC's gradient ------------------------------------------

def test_memberships_are_the_papers_triangles():
    assert memberships(-0.5, 0.5) == (1.0, 0.0, 0.0)
    assert memberships(-0.9, 0.5) == (1.0, 0.0, 0.0)       # saturating outside
    assert memberships(0.0, 0.5) == (0.0, 1.0, 0.0)
    assert memberships(0.25, 0.5) == pytest.approx((0.0, 0.5, 0.5))
    assert memberships(0.7, 0.5) == (0.0, 0.0, 1.0)
    for e in np.linspace(-1, 1, 41):
        assert sum(memberships(float(e), 0.5)) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(3))
def test_amcnfc_adaptation_raises_the_rate_while_bis_is_above_target(seed):
    alg = make_algorithm("amcnfc", seed=seed)
    alg.update(75.0, 0.0)                      # first sample: sets the clock only
    u0 = alg.u
    b0 = [row[1] for row in alg.alpha]
    alg.update(75.0, 1.0)
    # e = -0.25: rules Ne and Ze fire, half each; their offsets b_i must grow.
    assert [row[1] - b for row, b in zip(alg.alpha, b0)] == pytest.approx(
        [0.5 * 2 * 0.5 * 0.25, 0.5 * 2 * 0.5 * 0.25, 0.0], abs=0.5 * 2 * 3e-4 * (abs(u0) + 1))
    assert alg.u > u0
    # The paper's printed sign lowers it instead (started inside the limits, where it may move).
    flipped = make_algorithm("amcnfc", plant_sign=1, alpha_init=((0, 10), (0, 10), (0, 10)))
    flipped.update(75.0, 0.0)
    u0 = flipped.u
    flipped.update(75.0, 1.0)
    assert flipped.u < u0


def test_amcnfc_adaptation_lowers_the_rate_while_bis_is_below_target():
    alg = make_algorithm("amcnfc", alpha_init=((0, 20), (0, 20), (0, 20)))
    assert alg.update(35.0, 0.0) == pytest.approx(20.0)
    second = alg.update(35.0, 1.0)
    assert second < 20.0
    assert alg.update(35.0, 2.0) < second


def test_amcnfc_does_not_adapt_further_into_a_saturated_output():
    # BIS held high: the rate reaches 50 and the parameters then stop moving (without
    # the conditional adaptation the b_i would keep growing for as long as BIS is high).
    alg = make_algorithm("amcnfc", seed=4)
    for t in range(900):
        rate = alg.update(90.0, float(t))
        if t == 300:
            held = [row[:] for row in alg.alpha]
    assert rate == 50.0 and alg.alpha == held
    # So the rate comes off the limit within seconds once BIS is below target.
    t_off = next(t for t in range(900, 1200) if alg.update(45.0, float(t)) < 50.0)
    assert t_off - 900 < 15
    # The same at the lower limit.
    for t in range(1200, 2400):
        rate = alg.update(20.0, float(t))
        if t == 1800:
            held = [row[:] for row in alg.alpha]
    assert rate == 0.0 and alg.alpha == held
    t_on = next(t for t in range(2400, 2700) if alg.update(60.0, float(t)) > 0.0)
    assert t_on - 2400 < 15


def test_amcnfc_brings_bis_down_and_the_papers_sign_does_not():
    bis, rate = closed_loop(make_algorithm("amcnfc"), NOMINAL_PATIENT, 600)
    assert 40 <= bis[-1] <= 60
    bis_flipped, rate_flipped = closed_loop(make_algorithm("amcnfc", plant_sign=1), NOMINAL_PATIENT, 600)
    e0 = PATIENTS[NOMINAL_PATIENT].e0
    assert bis_flipped.min() > e0 - 2          # never anaesthetised
    assert rate_flipped[60:].max() == 0.0       # the rate was driven to zero and held there


# --- induction on the 13 patients -------------------------------------------------

@pytest.mark.parametrize("name,seed", [("amcnfc", s) for s in range(4)] + [("pid", 0), ("event-pid", 0)])
def test_induction_of_all_13_patients_stays_above_40_and_reaches_the_band(name, seed):
    for number in PATIENTS:
        bis, rate = closed_loop(make_algorithm(name, seed=seed), number, INDUCTION_S)
        assert bis.min() >= 40.0, f"{name} seed {seed}: patient {number} down to BIS {bis.min():.1f}"
        reached = np.flatnonzero((bis >= 40) & (bis <= 60))
        assert reached.size and reached[0] < 8 * 60, f"{name}: patient {number} not in 40-60 by 8 min"
        assert np.all((bis[-5 * 60:] >= 40) & (bis[-5 * 60:] <= 60)), f"{name}: patient {number} left the band"
        assert abs(bis[-60:].mean() - 50.0) < 3.0
        assert rate.min() >= 0.0 and rate.max() <= 50.0


def test_missing_samples_are_coped_with():
    # Only one BIS sample in three reaches the algorithm (dt = 3 s).
    for name in NAMES:
        bis, _ = closed_loop(make_algorithm(name), NOMINAL_PATIENT, INDUCTION_S, every_s=3)
        assert bis.min() >= 40.0 and 45.0 <= bis[-60:].mean() <= 55.0, name


def test_a_long_gap_adapts_no_more_than_max_dt_s():
    capped, gap = make_algorithm("amcnfc", seed=2), make_algorithm("amcnfc", seed=2)
    for alg, times in ((capped, (0.0, 1.0, 1.0 + 5.0)), (gap, (0.0, 1.0, 1.0 + 600.0))):
        for t in times:
            alg.update(80.0, t)
    assert gap.alpha == capped.alpha
    pid_capped, pid_gap = make_algorithm("pid"), make_algorithm("pid")
    for alg, times in ((pid_capped, (0.0, 1.0, 6.0)), (pid_gap, (0.0, 1.0, 601.0))):
        for t in times:
            alg.update(55.0, t)
    assert pid_gap.integral == pytest.approx(pid_capped.integral)


# --- maintenance under the Struys stimulation profile, with noise -----------------

@pytest.mark.parametrize("name", ["amcnfc", "pid"])
def test_maintenance_under_struys_stimulation_keeps_bis_mostly_in_band(name):
    maintenance_s = 60 * 60
    for number in (1, 6, 9, 10, NOMINAL_PATIENT):   # incl. the most sensitive (9) and a low E0 (10)
        alg = make_algorithm(name)
        sim = SimulatedPatient(PATIENTS[number], noise_seed=number,
                               disturbance=disturbance("realistic"), disturbance_start_s=INDUCTION_S)
        sample = sim.sample()
        bis, rate = [], []
        for _ in range(INDUCTION_S + maintenance_s):
            r = alg.update(sample.bis_measured, sample.t_s)
            sample = sim.step(r)
            bis.append(sample.bis_true)
            rate.append(r)
        bis, rate = np.array(bis[INDUCTION_S:]), np.array(rate[INDUCTION_S:])
        in_band = np.mean((bis >= 40) & (bis <= 60))
        assert in_band >= 0.7, f"{name}: patient {number} in 40-60 only {in_band:.0%} of maintenance"
        assert 45.0 <= np.median(bis) <= 55.0
        # It reacts to each rising stimulus (incision at 10 min, 20 min, the +30 stimuli at
        # 36, 41 and 47 min): more drug in the minute after than in the minute before.
        # (A rate frozen at the end of induction would keep the nominal patient in band
        # three quarters of the time too, so the band alone would not show control.)
        for edge_min in (10, 20, 36, 41, 47):
            i = edge_min * 60
            assert rate[i:i + 60].mean() > rate[i - 60:i].mean() + 5.0, (name, number, edge_min)


# --- limits, for any input -----------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(name=st.sampled_from(NAMES), seed=st.integers(0, 2**31), target=st.floats(30, 70),
       rate_max=st.floats(1.0, 50.0),
       samples=st.lists(st.tuples(st.floats(0, 100), st.floats(0, 30)), min_size=1, max_size=200))
def test_output_is_always_finite_and_within_the_limits(name, seed, target, rate_max, samples):
    for alg, high in ((make_algorithm(name, target_bis=target, seed=seed), 50.0),
                      (make_algorithm(name, target_bis=target, seed=seed, rate_max_mg_min=rate_max), rate_max)):
        t = 0.0
        for bis, dt in samples:
            t += dt
            rate = alg.update(bis, t)
            assert math.isfinite(rate) and 0.0 <= rate <= high


# --- event-based PID ---------------------------------------------------------------

def noisy_bis_trace():
    """A realistic BIS sequence: the nominal patient under PID, noise and stimulation."""
    pid = make_algorithm("pid")
    sim = SimulatedPatient(PATIENTS[NOMINAL_PATIENT], noise_seed=7,
                           disturbance=disturbance("realistic"), disturbance_start_s=600)
    sample, trace = sim.sample(), []
    for _ in range(2400):
        trace.append((sample.bis_measured, sample.t_s))
        sample = sim.step(pid.update(sample.bis_measured, sample.t_s))
    return trace


def test_event_pid_sends_fewer_changes_each_larger_than_its_threshold():
    pid, event = make_algorithm("pid"), make_algorithm("event-pid")
    threshold = event.settings.threshold_mg_min
    assert threshold > 0
    pid_out, event_out = [], []
    for bis, t in noisy_bis_trace():
        pid_out.append(pid.update(bis, t))
        event_out.append(event.update(bis, t))
        # The PID inside keeps running, and what is sent stays within the threshold of it.
        assert event.pid.rate_mg_min == pid_out[-1]
        assert abs(event_out[-1] - pid_out[-1]) <= threshold
    pid_changes = np.count_nonzero(np.diff(pid_out))
    event_steps = np.diff(event_out)
    changes = event_steps[event_steps != 0]
    assert pid_changes > 1000
    assert changes.size < pid_changes / 2
    assert np.all(np.abs(changes) > threshold)
    assert event.events == changes.size + 1     # and the first value


def test_event_pid_threshold_is_a_setting():
    outputs_by_threshold = {}
    for threshold in (0.0, 1.0, 10.0):
        alg = make_algorithm("event-pid", threshold_mg_min=threshold)
        out = np.array([alg.update(bis, t) for bis, t in noisy_bis_trace()])
        steps = np.diff(out)
        assert np.all(np.abs(steps[steps != 0]) > threshold)
        outputs_by_threshold[threshold] = np.count_nonzero(steps)
    pid = make_algorithm("pid")
    assert outputs_by_threshold[0.0] == np.count_nonzero(np.diff([pid.update(b, t) for b, t in noisy_bis_trace()]))
    assert outputs_by_threshold[0.0] > outputs_by_threshold[1.0] > outputs_by_threshold[10.0]


# --- determinism, reset, settings --------------------------------------------------

def outputs(alg, n=300):
    rng = np.random.default_rng(5)
    return [alg.update(float(b), float(t)) for t, b in enumerate(rng.uniform(30, 95, n))]


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_outputs_and_reset_restarts(name):
    a, b = make_algorithm(name, seed=11), make_algorithm(name, seed=11)
    first = outputs(a)
    assert first == outputs(b)
    a.reset()
    assert outputs(a) == first


def test_different_seeds_different_amcnfc_initialisation_within_the_papers_range():
    inits = [make_algorithm("amcnfc", seed=s).alpha for s in range(20)]
    assert len({tuple(map(tuple, a)) for a in inits}) == 20
    values = np.array(inits).ravel()
    assert values.min() >= -2.0 and values.max() <= 2.0 and values.std() > 0.5
    assert outputs(make_algorithm("amcnfc", seed=1)) != outputs(make_algorithm("amcnfc", seed=2))


def test_make_algorithm_names_unknown_algorithms_and_settings():
    with pytest.raises(ValueError, match="unknown algorithm 'mpc'.*amcnfc.*pid.*event-pid"):
        make_algorithm("mpc")
    with pytest.raises(ValueError, match="unknown setting.*kp_mg_min_per_bis.*accepted:.*k, K, eta"):
        make_algorithm("amcnfc", kp_mg_min_per_bis=1.0)
    with pytest.raises(ValueError, match="threshold_mg_min.*accepted"):
        make_algorithm("pid", threshold_mg_min=1.0)
    with pytest.raises(ValueError, match="k must be > 0"):
        make_algorithm("amcnfc", k=-1.0)
    with pytest.raises(ValueError, match="rate limits"):
        make_algorithm("pid", rate_max_mg_min=0.0)
    with pytest.raises(ValueError, match="target_bis"):
        make_algorithm("pid", target_bis=120)
    with pytest.raises(ValueError, match="plant_sign"):
        make_algorithm("amcnfc", plant_sign=0)
    alg = make_algorithm("event-pid", target_bis=45.0, seed=3, threshold_mg_min=1.5, ti_s=200.0)
    assert (alg.name, alg.target_bis, alg.settings.threshold_mg_min, alg.settings.ti_s) == \
        ("event-pid", 45.0, 1.5, 200.0)
    assert isinstance(make_algorithm("amcnfc"), AMCNFC) and isinstance(make_algorithm("pid"), PID)
    with pytest.raises(Exception):              # frozen settings
        AMCNFCSettings().k = 2.0  # type: ignore[misc]


def test_pid_converts_the_public_gains_and_integrates_conditionally():
    s = make_algorithm("pid").settings
    assert s.kp_mg_min_per_bis == pytest.approx(0.0375 * 60)
    pid = make_algorithm("pid")
    for t in range(100):                        # BIS 95: output saturated at 50 mg/min
        assert pid.update(95.0, float(t)) == 50.0
    assert pid.integral == 0.0                  # nothing wound up
    # Unsaturated: u = Kp (e + integral + D); a constant BIS gives D = 0.
    pid = make_algorithm("pid")
    pid.update(52.0, 0.0)
    rate = pid.update(52.0, 10.0)
    assert rate == pytest.approx(s.kp_mg_min_per_bis * (2.0 + min(10.0, s.max_dt_s) * 2.0 / s.ti_s))


def test_controller_algorithms_import_nothing_of_emulators_or_tools():
    folder = Path(__file__).resolve().parents[1] / "controller"
    for name in ("algorithms.py", "amcnfc.py", "pid.py", "algorithm_common.py"):
        tree = ast.parse((folder / name).read_text())
        for node in ast.walk(tree):
            modules = ([a.name for a in node.names] if isinstance(node, ast.Import)
                       else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for module in modules:
                assert module.split(".")[0] not in ("emulators", "tools"), f"{name} imports {module}"
