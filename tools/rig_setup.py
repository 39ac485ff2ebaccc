"""From a scenario (or command-line options) to the rig's configuration."""
from __future__ import annotations

from pathlib import Path

from emulators.pump_model import PumpConfig
from emulators.rig import RigConfig
from emulators.serial_device import SerialLineError, open_device, protocol_baud
from tools.scenario import Scenario
from tools.usage import UsageError


def pump_config(scenario: Scenario) -> PumpConfig:
    spec = scenario.pump
    return PumpConfig(concentration_mg_ml=spec.concentration_mg_ml, syringe_ml=int(spec.syringe_ml),
                      initial_volume_ml=spec.fill_ml, on_host_loss=spec.on_host_loss,
                      watchdog_timeout_s=spec.watchdog_ms / 1000,
                      rate_step_ml_h=spec.rate_resolution_ml_h, startup_lag=spec.startup_delay)


def rig_config(scenario: Scenario, record_dir: Path | None = None, endpoints_path: Path | None = None,
               run_dir: Path | None = None, can: dict | None = None, **overrides) -> RigConfig:
    """The rig's part of a scenario. The trend's phase column names the scenario's windows."""
    drift = scenario.patient.ec50_drift
    settings = dict(
        patient=scenario.patient.build(),
        patient_label=str(scenario.patient.table or scenario.patient.name or "custom"),
        duration_s=int(scenario.duration_s),
        noise_seed=scenario.noise.seed if scenario.noise.enabled else None,
        disturbance=scenario.disturbance,
        disturbance_start_s=scenario.disturbance_start_s if scenario.disturbance != "none" else None,
        phases=tuple((w.start_s, w.name) for w in scenario.windows()),
        drift_seed=drift.seed if drift else None,
        drift_cv=drift.cv if drift else 0.10,
        drift_tau_s=drift.tau_s if drift else 1800.0,
        pump_face=scenario.pump.face,
        bis_mode=scenario.bis.mode,
        bis_processing=scenario.bis.processing,
        bis_ascii_period_s=int(scenario.bis.ascii_period_s),
        bis_seed=scenario.noise.seed,
        clock=scenario.clock.mode,
        speed=scenario.clock.speed,
        hang_guard_s=scenario.clock.hang_guard_s,
        can=can,
        pump=pump_config(scenario),
        swap_below_ml=scenario.pump.swap_below_ml or None,
        events=tuple((e.t_s, e.kind, e.params) for e in scenario.events),   # ids e0, e1, ... in this order
        events_seed=scenario.events_seed,
        run_dir=run_dir,
        record_dir=record_dir,
        endpoints_path=endpoints_path,
    )
    settings.update({k: v for k, v in overrides.items() if v is not None})
    return RigConfig(**settings)


def check_serial_ports(config: RigConfig, options: dict[str, str]) -> None:
    """Before anything starts: open and close each serial device the configuration names
    (pyserial, the protocol's baud rate, 8N1, exclusive), so a path that is no serial device,
    a port open elsewhere or a URL pyserial refuses is one UsageError naming the option.
    `options`: the rig's line ("bis", "pump") -> the option that named its device."""
    ports = {"bis": config.bis_port, "pump": config.pump_serial_port}
    for line, option in options.items():
        if ports[line] is not None:
            baud = protocol_baud(line, config.bis_mode)
            try:
                open_device(ports[line], baud, line).close()
            except SerialLineError as error:
                raise UsageError(serial_port_error(error, option, baud)) from None


def serial_port_error(error: SerialLineError, option: str, baud: int) -> str:
    """The one line a command prints for a serial device it cannot open."""
    return f"{option}: cannot open {error.port!r} at {baud} baud 8N1: {error.reason}"
