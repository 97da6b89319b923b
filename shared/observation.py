"""The observation layout and the one featurizer that the agent, the sim and the trainer use.

`featurize` works on arrays over all agents a process hosts; a real drone is a batch of one.
Changing the layout (order, scaling, size) must bump `OBS_LAYOUT_VERSION`: policies carry
the version they were trained on and agents refuse a mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.activities import ActivityType
from shared.groups import Group
from shared.version import OBS_LAYOUT_VERSION

PATCH_CELLS = 5
"""The featurizer sees the PATCH_CELLS x PATCH_CELLS fire cells centred under the drone."""
SENSOR_CELLS = 11
"""A drone's fire sensor covers SENSOR_CELLS x SENSOR_CELLS cells (reports and reward)."""
DISTANCE_SCALE_M = 1000.0
WIND_SCALE_MPS = 10.0

_FIELDS: list[tuple[str, int]] = [
    ("target_dir", 2),  # unit vector east/north towards the activity target
    ("target_dist", 1),  # distance / DISTANCE_SCALE_M, clipped to [0, 3]
    ("velocity", 2),  # own velocity / own max speed
    ("water", 1),  # fraction of the tank left
    ("wind", 2),  # wind vector (towards), / WIND_SCALE_MPS
    ("activity", len(ActivityType)),  # one-hot activity type
    ("group", len(Group)),  # one-hot capability group
    ("fire_patch", PATCH_CELLS * PATCH_CELLS),  # intensity 0..1, rows north, cols east
]


@dataclass(frozen=True)
class ObsLayout:
    version: int
    slices: dict[str, slice]
    dim: int


def field_slices(fields: list[tuple[str, int]]) -> tuple[dict[str, slice], int]:
    """(name -> slice, total width) of consecutive named fields: every flat layout here."""
    slices, i = {}, 0
    for name, n in fields:
        slices[name] = slice(i, i + n)
        i += n
    return slices, i


def _build_layout() -> ObsLayout:
    return ObsLayout(OBS_LAYOUT_VERSION, *field_slices(_FIELDS))


LAYOUT = _build_layout()
OBS_DIM = LAYOUT.dim


def centre_patch(sensor_patch: np.ndarray) -> np.ndarray:
    """The PATCH_CELLS square at the centre of (N, SENSOR_CELLS, SENSOR_CELLS) sensor patches."""
    k = sensor_patch.shape[-1]
    lo = (k - PATCH_CELLS) // 2
    return sensor_patch[..., lo : lo + PATCH_CELLS, lo : lo + PATCH_CELLS]


def featurize(
    pos_en_m: np.ndarray,
    vel_en_mps: np.ndarray,
    max_speed_mps: np.ndarray,
    water_frac: np.ndarray,
    target_en_m: np.ndarray,
    wind_en_mps: np.ndarray,
    activity: np.ndarray,
    group: np.ndarray,
    fire_patch: np.ndarray,
) -> np.ndarray:
    """Observations float32[N, OBS_DIM].

    pos/vel/target/wind: (N, 2); max_speed/water_frac: (N,); activity/group: int (N,);
    fire_patch: (N, PATCH_CELLS, PATCH_CELLS) or (N, SENSOR_CELLS, SENSOR_CELLS) in 0..1.
    """
    n = pos_en_m.shape[0]
    obs = np.zeros((n, OBS_DIM), dtype=np.float32)
    s = LAYOUT.slices
    delta = target_en_m - pos_en_m
    dist = np.linalg.norm(delta, axis=1)
    obs[:, s["target_dir"]] = delta / np.maximum(dist, 1e-6)[:, None]
    obs[:, s["target_dist"]] = np.clip(dist / DISTANCE_SCALE_M, 0.0, 3.0)[:, None]
    obs[:, s["velocity"]] = vel_en_mps / np.maximum(max_speed_mps, 1e-6)[:, None]
    obs[:, s["water"]] = np.clip(water_frac, 0.0, 1.0)[:, None]
    obs[:, s["wind"]] = wind_en_mps / WIND_SCALE_MPS
    rows = np.arange(n)
    obs[rows, s["activity"].start + activity.astype(np.int64)] = 1.0
    obs[rows, s["group"].start + group.astype(np.int64)] = 1.0
    patch = fire_patch if fire_patch.shape[-1] == PATCH_CELLS else centre_patch(fire_patch)
    obs[:, s["fire_patch"]] = patch.reshape(n, -1)
    return obs
