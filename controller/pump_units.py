"""mg/min (the algorithms') <-> ml/h (the pump's wire), with the concentration
the driver read from the pump; shared by the CANopen and the Asena driver."""
from __future__ import annotations


class PumpRateUnits:
    """Mixed into a driver's PumpInfo, which has concentration_mg_ml,
    rate_min_ml_h and rate_max_ml_h."""

    concentration_mg_ml: float
    rate_min_ml_h: float
    rate_max_ml_h: float

    def mg_min_to_ml_h(self, rate_mg_min: float) -> float:
        return rate_mg_min * 60.0 / self.concentration_mg_ml

    def ml_h_to_mg_min(self, rate_ml_h: float) -> float:
        return rate_ml_h * self.concentration_mg_ml / 60.0

    @property
    def rate_min_mg_min(self) -> float:
        return self.ml_h_to_mg_min(self.rate_min_ml_h)

    @property
    def rate_max_mg_min(self) -> float:
        return self.ml_h_to_mg_min(self.rate_max_ml_h)
