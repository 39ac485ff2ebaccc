"""The PK/PD model against independent checks (MODEL.md)."""
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from emulators.patient import (NOMINAL_PATIENT, PATIENTS, Patient, PatientModel, PopulationModel,
                               continuous_matrices, hill_bis, lean_body_mass_kg, schnider,
                               table_patient, virtual_patients)


def test_lbm_james_formula_both_sexes():
    # By hand: 1.1*80 - 128*(80/180)^2 = 88 - 25.2840 = 62.7160
    assert lean_body_mass_kg("M", 80, 180) == pytest.approx(62.7160, abs=1e-3)
    # 1.07*60 - 148*(60/165)^2 = 64.2 - 19.5702 = 44.6298
    assert lean_body_mass_kg("F", 60, 165) == pytest.approx(44.6298, abs=1e-3)


def test_schnider_parameters_of_two_table_patients_by_hand():
    # Patient 1: 40 y, 163 cm, 54 kg, F. LBM = 1.07*54 - 148*(54/163)^2 = 41.5367
    pk1 = schnider(PATIENTS[1])
    assert pk1.v1_l == 4.27 and pk1.v3_l == 238
    assert pk1.v2_l == pytest.approx(18.9 + 0.391 * 13)                 # 23.983
    assert pk1.cl1_l_min == pytest.approx(1.89 - 1.0488 + 0.0681 * 17.4633 - 0.3696, abs=1e-4)  # 1.6610
    assert pk1.cl2_l_min == pytest.approx(1.602)
    assert pk1.cl3_l_min == 0.836 and pk1.ke0_per_min == 0.456
    # Patient 5: 28 y, 164 cm, 60 kg, M. LBM = 66 - 128*(60/164)^2 = 48.8673
    pk5 = schnider(PATIENTS[5])
    assert pk5.v2_l == pytest.approx(28.675)
    assert pk5.cl1_l_min == pytest.approx(1.89 - 0.7752 + 0.0681 * 10.1327 - 0.3432, abs=1e-4)  # 1.4616
    assert pk5.cl2_l_min == pytest.approx(1.89)


def test_table_has_thirteen_patients_and_the_nominal_one():
    assert len(PATIENTS) == 13 and NOMINAL_PATIENT == 13
    assert PATIENTS[13].ec50_ug_ml == 7.42 and PATIENTS[9].gamma == 6.89
    with pytest.raises(ValueError, match="unknown patient 0"):
        table_patient(0)


def test_steady_state_cp_is_rate_over_cl1():
    patient = PATIENTS[4]
    rate = 30.0
    # One ZOH step of ~4 months is the steady state for every compartment.
    model = PatientModel(patient, ts_s=1e7)
    model.step(rate)
    assert model.cp_ug_ml == pytest.approx(rate / patient.pk_params.cl1_l_min, rel=1e-9)
    assert model.ce_ug_ml == pytest.approx(model.cp_ug_ml, rel=1e-9)


def test_mass_balance_drug_in_equals_eliminated_plus_in_compartments():
    patient = PATIENTS[7]
    pk = patient.pk_params
    model = PatientModel(patient)
    rates = [50.0] * 300 + [10.0] * 600 + [0.0] * 300
    # Eliminated drug, integrated independently: augment the continuous system
    # with dE/dt = k10 A1 and take the exact ZOH step of that.
    a, b = continuous_matrices(pk)
    aug = np.zeros((6, 6))
    aug[:4, :4], aug[:4, 5] = a, b
    aug[4, 0] = pk.cl1_l_min / pk.v1_l / 60.0
    phi = scipy.linalg.expm(aug)
    state = np.zeros(5)
    for r in rates:
        model.step(r)
        state = phi[:5, :5] @ state + phi[:5, 5] * r
    given_mg = sum(rates) / 60.0
    in_body_mg = sum(model.x[:3])
    assert given_mg == pytest.approx(model.given_mg)
    assert given_mg == pytest.approx(in_body_mg + state[4], rel=1e-9)
    assert in_body_mg < given_mg  # something was eliminated


def test_effect_site_follows_cp_at_rate_ke0():
    patient = PATIENTS[13]
    model = PatientModel(patient)
    for _ in range(120):
        model.step(40.0)
    fine = PatientModel(patient, ts_s=1e-3)
    fine.x = list(model.x)
    cp, ce = model.cp_ug_ml, model.ce_ug_ml
    fine.step(0.0)
    dce_dt_per_min = (fine.ce_ug_ml - ce) / 1e-3 * 60.0
    assert dce_dt_per_min == pytest.approx(0.456 * (cp - ce), rel=1e-3)
    assert cp > ce > 0


def test_zoh_step_matches_fine_ode_integration():
    patient = PATIENTS[9]
    a, b = continuous_matrices(patient.pk_params)
    rates = [50.0] * 60 + [5.0] * 60 + [0.0] * 30 + [25.0] * 50
    model = PatientModel(patient)
    x = np.zeros(4)
    for k, r in enumerate(rates):
        sol = scipy.integrate.solve_ivp(lambda t, y: a @ y + b * r, (k, k + 1), x,
                                        method="DOP853", rtol=1e-12, atol=1e-15)
        x = sol.y[:, -1]
        model.step(r)
        assert np.allclose(model.x, x, rtol=1e-6, atol=0)


def test_hill_curve():
    p = PATIENTS[2]
    assert hill_bis(p.ec50_ug_ml, p) == pytest.approx(p.e0 - p.emax / 2)
    assert hill_bis(0.0, p) == p.e0
    assert hill_bis(1e6, PATIENTS[6]) == 0.0  # Emax > E0: clipped at 0


def test_step_returns_the_hill_curve_of_its_own_ce():
    """step() inlines the Hill equation: it must agree with hill_bis, clipping included
    (Emax > E0 for both patients: a deep Ce gives below 0 unclipped), and follow a changed EC50."""
    for number in (6, 13):
        model = PatientModel(PATIENTS[number])
        seen = set()
        for k in range(1200):
            if k == 600:
                model.ec50_ug_ml *= 0.5        # drift: the returned BIS follows at once
            bis = model.step(400.0 if k < 900 else 0.0)
            assert bis == hill_bis(model.ce_ug_ml, model.patient, model.ec50_ug_ml)
            assert model.bis == bis
            seen.add(bis)
        assert min(seen) == 0.0 and max(seen) > 50.0    # clipped at depth, and came back up


def test_step_refuses_a_bad_rate():
    model = PatientModel(PATIENTS[13])
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite non-negative"):
            model.step(bad)
    assert model.t_s == 0.0 and model.x == [0.0, 0.0, 0.0, 0.0]


def crossing_time_s(patient, rate=50.0, level=50.0):
    model = PatientModel(patient)
    previous = model.bis
    for k in range(1, 3600):
        bis = model.step(rate)
        if bis <= level:
            return k - 1 + (previous - level) / (previous - bis)
        previous = bis
    raise AssertionError("BIS never reached the level")


def test_time_to_bis_50_at_50_mg_min_is_in_the_range_of_model_md(capsys):
    times = {n: crossing_time_s(p) for n, p in PATIENTS.items()}
    with capsys.disabled():
        print("\ntime to BIS 50 at 50 mg/min (s): "
              + ", ".join(f"{n}: {t:.1f}" for n, t in times.items()))
    assert all(134 <= t < 240 for t in times.values())
    assert 185 <= times[NOMINAL_PATIENT] < 186
    assert min(times.values()) < 136 and max(times.values()) > 238  # the range is spanned


def test_population_path_equals_single_patients():
    patients = list(PATIENTS.values())
    population = PopulationModel(patients)
    singles = [PatientModel(p) for p in patients]
    rates = np.linspace(0, 50, len(patients))
    for _ in range(200):
        bis = population.step(rates)
        for model, r in zip(singles, rates):
            model.step(float(r))
    assert np.allclose(bis, [m.bis for m in singles], rtol=1e-12)
    assert np.allclose(population.ce_ug_ml, [m.ce_ug_ml for m in singles], rtol=1e-12)


def test_virtual_patients_are_seeded_and_spread_log_normally():
    a = virtual_patients(400, seed=1)
    b = virtual_patients(400, seed=1)
    c = virtual_patients(400, seed=2)
    assert a == b and a != c
    base = PATIENTS[NOMINAL_PATIENT]
    ec50 = np.array([p.ec50_ug_ml for p in a])
    assert np.mean(ec50) == pytest.approx(base.ec50_ug_ml, rel=0.05)   # the mean is kept
    assert np.std(np.log(ec50)) == pytest.approx(math.sqrt(math.log(1 + 0.3**2)), rel=0.15)
    v1 = np.array([p.pk_params.v1_l for p in a])
    assert np.all(v1 > 0) and np.std(v1) > 0.5


def test_bad_patient_and_rate_are_refused():
    with pytest.raises(ValueError, match="sex"):
        Patient(40, 170, 70, "X", 6, 95, 90, 2)
    with pytest.raises(ValueError, match="weight_kg"):
        Patient(40, 170, -1, "F", 6, 95, 90, 2)
    with pytest.raises(ValueError, match="rate"):
        PatientModel(PATIENTS[1]).step(-1.0)
    with pytest.raises(ValueError, match="rate"):
        PatientModel(PATIENTS[1]).step(float("nan"))
