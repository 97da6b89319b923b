"""The one conversion between Firefleet's local frame and geodetic coordinates.

Positions everywhere are ENU metres about the incident origin (`shared.units`); a vehicle
(MAVSDK), the emulator and the station's recordings need latitude/longitude. A local
flat-earth projection about a `GeoOrigin` is enough for a fire ground: it is good to
centimetres within a few kilometres (the error grows as d^2/R).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_378_137.0
"""WGS-84 equatorial radius; the flat-earth projection below scales by it."""


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic point that ENU (0, 0, 0) stands for (a vehicle's home at connect time,
    or the incident origin a station's recording is drawn about)."""

    lat_deg: float
    lon_deg: float
    amsl_m: float


SITL_HOME = GeoOrigin(lat_deg=-35.363261, lon_deg=149.165230, amsl_m=584.0)
"""ArduPilot SITL's default home (CMAC, Canberra): the emulator's home, and the origin a
recording is drawn about when none is configured (simulated runs have no real place)."""


def enu_to_global(east_m: float, north_m: float, up_m: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """ENU metres about `origin` -> (lat_deg, lon_deg, AMSL m), local flat-earth projection.

    AMSL = origin AMSL + up (flat terrain assumed).
    """
    lat = origin.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return lat, lon, origin.amsl_m + up_m


def global_to_enu(lat_deg: float, lon_deg: float, amsl_m: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, AMSL m) -> ENU metres about `origin`; the inverse of `enu_to_global`."""
    north = math.radians(lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - origin.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))
    return east, north, amsl_m - origin.amsl_m
