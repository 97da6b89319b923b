"""Activity types and the Activity record that phase 1 produces and agents execute."""

from __future__ import annotations

import enum

import msgspec

from shared.groups import Group


class ActivityType(enum.IntEnum):
    FIGHT_EDGE = 0
    FIGHT_HOTSPOT = 1

    @property
    def key(self) -> str:
        return {ActivityType.FIGHT_EDGE: "edge", ActivityType.FIGHT_HOTSPOT: "hotspot"}[self]

    @classmethod
    def parse(cls, text: str) -> "ActivityType":
        for a in cls:
            if a.key == text or a.name.lower() == text.lower():
                return a
        raise ValueError(f"unknown activity type {text!r}; expected one of {[a.key for a in cls]}")


PREDICTED_PREFIX = "p-"
"""Id prefix of a predicted hotspot activity (`Activity.predicted`)."""


class Activity(msgspec.Struct, frozen=True, forbid_unknown_fields=False, gc=False):
    """One activity w_jt of the decomposed task W(t).

    `target_*` is where an agent should work (segment midpoint or hotspot centroid);
    `points_en_m` is the geometry (edge cells or hotspot cells, flattened e,n pairs, capped).
    `complexity` is c(w); `min_group` is C(w) expressed as the least capable group that may
    take it; `required_agents` is r(w) >= 1.
    """

    id: str
    type: ActivityType
    target_east_m: float
    target_north_m: float
    radius_m: float
    complexity: float
    min_group: Group
    required_agents: int = 1
    points_en_m: list[float] = []

    @property
    def predicted(self) -> bool:
        """A hotspot the station's forecaster predicts (phase1.forecast): a region that is not a
        hotspot yet but will be within the forecast horizon. Its id starts with PREDICTED_PREFIX
        ("p-"; hotspots of the map as it is are "h-", edge segments "e-"). Carried by the id, not
        a field, so the wire schema (and its lock) is unchanged and older agents see an ordinary
        hotspot."""
        return self.type == ActivityType.FIGHT_HOTSPOT and self.id.startswith(PREDICTED_PREFIX)
