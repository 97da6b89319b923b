"""Deterministic lockstep of fire replicas (issue 10 item 4): the pieces the world authority
(`sim.world_server`) and its hosts (`sim.world_link`) share.

Why lockstep replicas: every swarm host senses the fire under each of its drones every decision
step, for thousands of drones; serving that from one authority would cost a round trip of
patches per step. Instead every host keeps a replica of the one fire, built from the world's
announced scenario, and every fire step applies exactly the same water in the same order before
stepping: the replicas stay bit-identical, so sensing is local and free. What crosses the
network per step is only the water (a few bytes per spraying drone).

Determinism holds because (a) `build_scenario` is a pure function of its config and seed,
(b) the grid fire (`sim.fire.model.FireModel.step`) draws `rng.random(shape)` each step only
when something burns and something is receptive, which is a function of its state, so replicas
in the same state draw the same numbers from the same seeded generator, (c) the Rothermel
fire's `rng` is not consumed today (`sim.fire.rothermel_model`), (d) every replica applies the
merged drops of a step as one array in the canonical order (hosts sorted by id, each host's
drops by vehicle index), so even the floating-point sums of `np.add.at` agree. `fire_digest`
checks it every report round: the state arrays, the clock and the generator's state.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass

import numpy as np

from shared import codec, keys, limits
from shared.errors import BadMessage
from shared.messages import MergedDrops, WaterDrops, WorldScenario
from sim.scenario import ScenarioConfig


def fire_digest(fire) -> str:
    """A 128-bit hash of everything that decides the fire's future: its state arrays (the
    grid fire's intensity, fuel, moisture, burnt, water on cells; the Rothermel fire's
    snapshot and added moisture), its clock and its random generator's state."""
    h = hashlib.blake2b(digest_size=16)
    snap = fire.snapshot()
    for name in sorted(snap):
        h.update(name.encode())
        h.update(np.ascontiguousarray(snap[name]).tobytes())
    for name in ("water_on_cell_l",):
        s = getattr(fire, "s", None)
        if s is not None and hasattr(s, name):
            h.update(np.ascontiguousarray(getattr(s, name)).tobytes())
    if hasattr(fire, "added_moisture"):
        h.update(np.ascontiguousarray(fire.added_moisture).tobytes())
    h.update(struct.pack("<d", float(fire.time_s)))
    rng = getattr(fire, "rng", None)
    if rng is not None:
        h.update(json.dumps(rng.bit_generator.state, sort_keys=True, default=str).encode())
    return h.hexdigest()


def scenario_message(cfg: ScenarioConfig) -> WorldScenario:
    return WorldScenario(seed=cfg.seed, grid_cells=cfg.grid_cells, cell_m=cfg.cell_m, fire_units=cfg.fire_units,
                         hotspots=cfg.hotspots, wind_speed_mps=cfg.wind_speed_mps, wind_to_deg=cfg.wind_to_deg,
                         base_moisture=cfg.base_moisture, staging_ring_m=cfg.staging_ring_m, fire_model=cfg.fire_model)


def scenario_config(msg: WorldScenario) -> ScenarioConfig:
    """The world's scenario as this host's config (ValueError if the generator refuses it)."""
    return ScenarioConfig(seed=msg.seed, grid_cells=msg.grid_cells, cell_m=msg.cell_m, fire_units=msg.fire_units,
                          hotspots=msg.hotspots, wind_speed_mps=msg.wind_speed_mps, wind_to_deg=msg.wind_to_deg,
                          base_moisture=msg.base_moisture, staging_ring_m=msg.staging_ring_m,
                          fire_model=msg.fire_model)


@dataclass
class Drops:
    """Water for one fire step: where and how much (float64), in the order it is applied."""

    pos_en_m: np.ndarray
    litres: np.ndarray
    index: np.ndarray | None = None
    """The host's vehicle index of each drop (a host's own drops only)."""

    @staticmethod
    def empty() -> "Drops":
        return Drops(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int32))

    @staticmethod
    def of_vehicles(pos_en_m: np.ndarray, litres: np.ndarray) -> "Drops":
        """The drops of a host's vehicles this tick: those that let water go, by vehicle index."""
        litres = np.asarray(litres, np.float64)
        idx = np.flatnonzero(litres > 0).astype(np.int32)
        return Drops(np.asarray(pos_en_m, np.float64)[idx].copy(), litres[idx].copy(), idx)

    def __len__(self) -> int:
        return len(self.litres)


def _unpack_xy_l(pos, litres) -> tuple[np.ndarray, np.ndarray]:
    p = codec.unpack_array(pos, "float64")
    w = codec.unpack_array(litres, "float64", ndim=1)
    n = len(w)
    if n > limits.MAX_WATER_DROPS:
        raise BadMessage(codec.TOO_LARGE, f"{n} drops")
    if p.shape != (n, 2):
        raise BadMessage(codec.BAD_ARRAY, f"positions {p.shape} for {n} drops")
    if not (np.isfinite(p).all() and np.isfinite(w).all()) or (w < 0).any():
        raise BadMessage(codec.BAD_VALUE, "drop positions or litres not finite, or litres < 0")
    return p, w


WORLD_SENDER = "world"
"""The `sender` of the world's messages (one world per key space)."""


def decode_drops(key: str, payload: bytes) -> WaterDrops:
    """A host's `WaterDrops` as the world takes it from `sim/host/{id}/drops`: ingress checks,
    the sender and `host_id` both the key's host (arrays: `unpack_drops`)."""
    host = keys.chunk(key, keys.SIM_HOST_ID_CHUNK)
    msg = codec.decode_ingress(payload, WaterDrops, sender_in_key=host)
    if msg.host_id != host:
        raise BadMessage(codec.SENDER_MISMATCH, f"host {msg.host_id!r} on the key of {host!r}")
    return msg


def decode_merged(payload: bytes) -> tuple[MergedDrops, Drops]:
    """The world's `MergedDrops` as a host takes it: ingress checks, the world's sender, the arrays."""
    msg = codec.decode_ingress(payload, MergedDrops, sender_in_key=WORLD_SENDER)
    return msg, unpack_merged(msg)


def unpack_drops(msg: WaterDrops) -> Drops:
    """A host's drops, checked: shapes agree, values finite, litres >= 0, indices ascending."""
    p, w = _unpack_xy_l(msg.pos_en_m, msg.litres)
    idx = codec.unpack_array(msg.agent_index, "int32", ndim=1)
    if len(idx) != len(w):
        raise BadMessage(codec.BAD_ARRAY, f"{len(idx)} indices for {len(w)} drops")
    if len(idx) and ((idx < 0).any() or (np.diff(idx) <= 0).any()):
        raise BadMessage(codec.BAD_VALUE, "drop indices must ascend from 0")
    return Drops(p, w, idx)


def unpack_merged(msg: MergedDrops) -> Drops:
    p, w = _unpack_xy_l(msg.pos_en_m, msg.litres)
    if sum(msg.counts) != len(w):
        raise BadMessage(codec.BAD_VALUE, f"counts sum {sum(msg.counts)} for {len(w)} drops")
    return Drops(p, w)


def merge(by_host: dict[str, Drops]) -> tuple[list[str], list[int], Drops]:
    """The canonical merge: hosts sorted by id, each host's drops in its own (index) order."""
    hosts = sorted(by_host)
    parts = [by_host[h] for h in hosts]
    if not parts:
        return [], [], Drops.empty()
    pos = np.concatenate([d.pos_en_m.reshape(-1, 2) for d in parts]) if parts else np.zeros((0, 2))
    lit = np.concatenate([d.litres for d in parts])
    return hosts, [len(d) for d in parts], Drops(pos, lit)


def apply(fire, drops: Drops, credit=None, own: Drops | None = None, n_own: int = 0) -> None:
    """Every replica's one way to take a step's water: the merged drops in their order. With a
    threat credit (`sim.threat_reward.ThreatReward`, the host's own agents), it sees the
    host's own drones' water before and after, as `fly_and_spray` does (a cell wetted by two
    hosts' drones in one second credits each host's drones with their share of their own
    host's litres: an approximation, documented in docs/multi-host.md)."""
    if credit is not None and own is not None:
        pos = np.zeros((n_own, 2))
        lit = np.zeros(n_own)
        if len(own):
            pos[own.index] = own.pos_en_m
            lit[own.index] = own.litres
        credit.before_water(pos, lit)
    if len(drops):
        fire.apply_water(drops.pos_en_m, drops.litres)
    if credit is not None and own is not None:
        credit.after_water()
