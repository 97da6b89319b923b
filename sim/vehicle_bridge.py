"""A real vehicle's side of the simulation world (issue 10 item 5): a world host of one drone.

A drone flown through MAVLink (the emulator `sim.mavlink_emulator`, and so, unchanged, ArduPilot
SITL or hardware) flies its edge agent like any drone; this bridge joins the world beside it as a
host of one (host id = the drone's agent id), keeps a lockstep replica of the world's fire
(`sim.world_link.WorldLink`), and every fire step:

1. samples the vehicle (`VehicleProbe`): its GPS position and the water left in its tank;
2. sends one drop (`WaterDrops`): the position converted to the scenario's frame with the world's
   announced geodetic origin (`WorldAnnouncement.origin_*`, `shared.geo`), and the litres the
   tank lost since the previous sample (a refill is no water on the fire);
3. takes the world's merge, applies it to its replica and steps it (the same water, in the same
   order, as every other replica: the drone's water lands on every host's fire);
4. publishes the replica's patch under the drone (`SensedPatch` on `keys.sim_sensed(id)`), which
   the drone's `[sensors] fire = "world"` sensor (`edge_agent.world_sensor`) reads.

Timing: the drop of step k is the vehicle as sampled when the bridge sends step k, right after the
merge of step k-1; in a `realtime` world (paced to the vehicle's time) that is within one fire step
of where the water fell. Sampling the tank per step makes the litres exact over the run (their sum
is what left the tank) and at most one step late.

`EmulatorProbe` reads the emulator object directly (tests, one process). For SITL or hardware,
`sim.mavlink_probe.MavlinkProbe` listens to the vehicle's MAVLink stream as a second client
(GLOBAL_POSITION_INT and the pump's SERVO_OUTPUT_RAW); `firefleet sim bridge` runs it
(docs/multi-host.md).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shared import codec, keys
from shared.geo import GeoOrigin, enu_to_global, global_to_enu
from shared.messages import SensedPatch, header
from shared.transport import ZenohTransport
from sim.lockstep import Drops, scenario_config
from sim.scenario import build_scenario
from sim.sensors import SimulatedFireSensor
from sim.world_link import WorldLink

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VehicleSample:
    lat_deg: float
    lon_deg: float
    amsl_m: float
    water_l: float
    """Water left in the tank."""


class VehicleProbe(Protocol):
    def sample(self) -> VehicleSample: ...


class EmulatorProbe:
    """The emulated vehicle's true position and tank, read from the emulator object."""

    def __init__(self, emulator) -> None:  # sim.mavlink_emulator.MavlinkVehicleEmulator
        self.emulator = emulator

    def sample(self) -> VehicleSample:
        s = self.emulator.state
        lat, lon, amsl = enu_to_global(*s.position_enu, self.emulator.home_origin)
        return VehicleSample(lat, lon, amsl, float(s.water_l))


@dataclass
class BridgeResult:
    steps: int = 0
    water_l: float = 0.0
    """Litres this drone let go, as sent to the world."""
    patches: int = 0
    divergences: int = 0
    positions_en_m: list[tuple[float, float]] = field(default_factory=list)
    """The vehicle's scenario position at every step's drop."""


class VehicleBridge:
    def __init__(self, transport: ZenohTransport, agent_id: str, probe: VehicleProbe, *,
                 join_timeout_s: float = 60.0, world_timeout_s: float = 900.0,
                 on_step: Callable[[int, object], None] | None = None) -> None:
        """`on_step(k, fire)` sees the replica after each step (tests compare with it)."""
        self.t = transport
        self.agent_id = agent_id
        self.probe = probe
        self.link = WorldLink(transport, agent_id, agents=1, join_timeout_s=join_timeout_s,
                              world_timeout_s=world_timeout_s)
        self.on_step = on_step or (lambda k, fire: None)
        self.result = BridgeResult()
        self.origin: GeoOrigin | None = None
        self._seq = 0

    def position_en(self, s: VehicleSample) -> np.ndarray:
        assert self.origin is not None
        e, n, _ = global_to_enu(s.lat_deg, s.lon_deg, s.amsl_m, self.origin)
        return np.array([e, n], np.float64)

    def run(self, stop: threading.Event | None = None) -> BridgeResult:
        stop = stop or threading.Event()
        ann = self.link.join()
        self.origin = GeoOrigin(ann.origin_lat_deg, ann.origin_lon_deg, ann.origin_amsl_m)
        fire = build_scenario(scenario_config(ann.scenario)).fire
        sensor = SimulatedFireSensor(fire)
        res = self.result
        last_water: float | None = None
        for k in range(ann.steps):
            if stop.is_set():
                break
            s = self.probe.sample()
            pos = self.position_en(s)
            litres = max(0.0, last_water - s.water_l) if last_water is not None else 0.0
            last_water = s.water_l
            res.water_l += litres
            res.positions_en_m.append((float(pos[0]), float(pos[1])))
            self.link.step(k, fire, Drops.of_vehicles(pos[None], np.array([litres])))
            sensed = sensor.sense(pos[None])
            self._seq += 1
            msg = SensedPatch(**header(self.agent_id, self._seq, fire.time_s), agent_id=self.agent_id,
                              world_id=ann.world_id, step=k, time_s=float(fire.time_s), pos_en_m=pos.tolist(),
                              origin_en_m=sensed.origin_en_m[0].astype(float).tolist(), cell_m=float(sensed.cell_m),
                              patch=codec.pack_array(sensed.patch[0].astype(np.float32)))
            self.t.put(keys.sim_sensed(self.agent_id), codec.encode(msg), keys.QOS_SIM_STEP)
            res.patches += 1
            res.steps = k + 1
            self.on_step(k, fire)
        res.divergences = self.link.divergences
        return res
