"""The in-process runner: a scenario with no processes and no bus, for tuning.

The same objects as a bus session, in the same order per tick (see
emulators/rig.py): the patient, the BIS monitor's measurement model, the
algorithm, the pump model with its quantization. What is left out is the
wire: the rate goes to the pump as the drivers would put it on the wire
(ml/h with 0.01 ml/h resolution, computed with the pump's concentration), so
a lockstep bus session and this runner give the same BIS trajectory.
"""
from __future__ import annotations

from emulators.bis_model import BisMonitorModel
from emulators.pump_model import PumpRefusal, SyringePump
from emulators.rig import phase_at, simulated_patient, swap_syringe_if_low, trend_row
from controller.algorithms import make_algorithm
from protocol import asena, bis_binary, pump_profile
from tools.rig_setup import rig_config
from tools.scenario import Scenario

ASENA_RATE_MIN_ML_H = 0.1    # the Asena wire refuses lower rates: the host sends INF_STOP


def wire_rate_ml_h(rate_mg_min: float, concentration_mg_ml: float, face: str,
                   rate_min_ml_h: float) -> float:
    """The rate in ml/h as the driver puts it on the pump's wire (same rounding; the
    Asena host sends INF_STOP below the minimum, the CANopen master a setpoint of 0)."""
    rate_ml_h = rate_mg_min * 60.0 / concentration_mg_ml
    if face == "serial":
        return float(asena.format_decimal(rate_ml_h, asena.RATE_DECIMALS))
    return pump_profile.wire_to_rate_ml_h(pump_profile.setpoint_wire(rate_ml_h, rate_min_ml_h))


def bis_on_wire(bis: float) -> float:
    """BIS as the monitor's frames carry it (tenths, in both modes)."""
    return bis_binary.TrendBlock.from_values(bis=bis).bis


def run_inprocess(scenario: Scenario) -> list[dict]:
    """Run the scenario; return the trend rows (the columns of the rig's trend.csv)."""
    config = rig_config(scenario)
    patient = simulated_patient(config)
    monitor = BisMonitorModel(processing=config.bis_processing, seed=config.bis_seed)
    pump = SyringePump(config.pump)
    algorithm = make_algorithm(scenario.algorithm.name, target_bis=scenario.target_bis,
                               seed=scenario.algorithm.seed, **scenario.algorithm.settings_dict())
    concentration = config.pump.concentration_mg_ml
    sample_period = config.bis_ascii_period_s if config.bis_mode == "ascii" else 1
    rows = []
    for k in range(config.duration_s):
        t_s = float(k)
        sample = patient.sample()
        reading = monitor.update(sample)
        if k % sample_period == 0 and reading.bis is not None:
            rate_mg_min = algorithm.update(bis_on_wire(reading.bis), t_s)
            rate_ml_h = wire_rate_ml_h(rate_mg_min, concentration, scenario.pump.face,
                                       config.pump.rate_min_ml_h)
            try:
                if scenario.pump.face == "serial" and rate_ml_h < ASENA_RATE_MIN_ML_H:
                    pump.stop()
                else:
                    if not pump.running:
                        pump.start()
                    pump.set_rate(rate_ml_h)
            except PumpRefusal:
                pass  # as on the wire: the pump keeps its last accepted rate
        delivered = pump.tick(t_s, 1.0)
        rate_mg_min = delivered.mean_rate_ml_h * concentration / 60.0
        swap_syringe_if_low(pump, config.swap_below_ml)
        rows.append(trend_row(phase_at(config.phases, t_s), sample, reading, pump, rate_mg_min))
        patient.step(rate_mg_min)
    return rows
