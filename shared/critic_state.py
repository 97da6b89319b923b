"""The layout of the centralised critic's input: what the simulator knows about a drone's
situation beyond its own observation (MAPPO's agent-specific global state, Yu et al. 2022).

Only the critic sees it, and only in training: the actor (the exported ONNX policy a drone
flies) still sees `shared.observation` alone. The simulator computes it (`sim.critic_state`)
beside each observation it records; the learner appends it to the observation as the
critic's input when a line is configured with a centralised critic. Changing the layout
must bump `STATE_LAYOUT_VERSION`: a critic stores the version it was built for and is
rebuilt (fresh, warmed up) when it differs.

Every "threat" is the fire threat of `sim.threat_reward`: a burning cell's intensity times
(1 + H * S_c), S_c its ignition rate on receptive neighbours; log1p-scaled.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.observation import field_slices

STATE_LAYOUT_VERSION = 1

NEAR_CELLS = 7
"""threat_near: the NEAR_CELLS x NEAR_CELLS cells centred on the drone's cell."""
WIDE_BLOCKS = 5
WIDE_BLOCK_CELLS = 5
"""threat_wide: WIDE_BLOCKS x WIDE_BLOCKS blocks of WIDE_BLOCK_CELLS^2 cells each, centred on the drone."""
TARGET_BLOCKS = 3
TARGET_BLOCK_CELLS = 3
"""threat_target: the same around the drone's activity target."""

_FIELDS: list[tuple[str, int]] = [
    ("threat_near", NEAR_CELLS * NEAR_CELLS),  # rows north, cols east
    ("threat_wide", WIDE_BLOCKS * WIDE_BLOCKS),
    ("threat_target", TARGET_BLOCKS * TARGET_BLOCKS),
    ("home_dist", 1),  # distance to the refill point / 1000 m
    ("crowd", 2),  # other drones on the same cell, in the 3 x 3 cells around it (/ 10)
    ("fire", 2),  # log1p of the fire's total threat, burning cells / 1000
]


@dataclass(frozen=True)
class StateLayout:
    version: int
    slices: dict[str, slice]
    dim: int


STATE_LAYOUT = StateLayout(STATE_LAYOUT_VERSION, *field_slices(_FIELDS))
STATE_DIM = STATE_LAYOUT.dim

__all__ = ["STATE_LAYOUT", "STATE_DIM", "STATE_LAYOUT_VERSION", "StateLayout"]
