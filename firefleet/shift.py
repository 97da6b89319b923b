"""The major change of the adaptation metrics (appendix A.3.6): what a shifted world looks like.

The paper's "major perturbations such as drastic changes in wind speeds and humidity" is, here,
the wind turned by `wind_turn_deg`, its speed multiplied by `wind_speed_factor` and the fuel's
ambient moisture moved by `moisture_delta` (a fraction of dry mass; negative = drier). A turn
alone can make the task easier (the fire's head may run into fuel that is already burnt or off
the staging side), which is why training configs can make the shift harder as well.

One definition, used by training (`firefleet.train`), evaluation (`firefleet.evaluate`) and the
adaptation metrics (`firefleet.adaptation`), so the three fly the same shifted world.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from sim.scenario import ScenarioConfig


@dataclass(frozen=True)
class Shift:
    wind_turn_deg: float = 0.0
    wind_speed_factor: float = 1.0
    moisture_delta: float = 0.0

    def __post_init__(self) -> None:
        if not self.wind_speed_factor > 0:
            raise ValueError(f"wind_speed_factor must be > 0, got {self.wind_speed_factor}")
        if not -1.0 < self.moisture_delta < 1.0:
            raise ValueError(f"moisture_delta must be within (-1, 1), got {self.moisture_delta}")

    @property
    def is_identity(self) -> bool:
        return self.wind_turn_deg % 360.0 == 0.0 and self.wind_speed_factor == 1.0 and self.moisture_delta == 0.0

    def apply(self, cfg: ScenarioConfig) -> ScenarioConfig:
        """`cfg` in the shifted world; the moisture is kept within [0.02, 0.6], the range the
        scenario's fuel map is drawn in (sim.scenario)."""
        if self.is_identity:
            return cfg
        return replace(cfg, wind_to_deg=(cfg.wind_to_deg + self.wind_turn_deg) % 360.0,
                       wind_speed_mps=cfg.wind_speed_mps * self.wind_speed_factor,
                       base_moisture=min(0.6, max(0.02, cfg.base_moisture + self.moisture_delta)))

    def describe(self) -> str:
        """Words for reports, e.g. "the wind turned by 90°, its speed ×2, fuel moisture −0.03"."""
        parts = [f"the wind turned by {self.wind_turn_deg:g}°"]
        if self.wind_speed_factor != 1.0:
            parts.append(f"its speed ×{self.wind_speed_factor:g}")
        if self.moisture_delta:
            parts.append(f"fuel moisture {self.moisture_delta:+g}".replace("-", "−"))
        return ", ".join(parts)


NO_SHIFT = Shift()
