"""Real containment records (the paper's firefighter data, when a user has them) as CSV.

Columns (a header row is required; other columns are ignored):

    size            fire size class: small | medium | large (sim.scenario.FIRE_SIZES_FU)
    hotspots        number of hotspots, an integer >= 0
    containment_s   seconds from the start of the response until the fire was contained, > 0
    water_l         litres of water (or equivalent) used, >= 0

One row per fire. The rows are matched to the simulated scenarios by (size, hotspots), not by
seed: a record is not the same fire, so its comparison is unpaired.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

from sim.scenario import FIRE_SIZES_FU

COLUMNS = ("size", "hotspots", "containment_s", "water_l")


class RecordsError(ValueError):
    """A records file that cannot be read as documented above."""


@dataclass(frozen=True)
class Record:
    size: str
    hotspots: int
    containment_s: float
    water_l: float

    @property
    def scenario(self) -> str:
        return f"{self.size}-h{self.hotspots}"  # as firefleet.evaluate.EvalScenario.name


def load_records(path: Path) -> list[Record]:
    """The records of `path`; RecordsError names the file, line and column of the first fault."""
    try:
        f = open(path, newline="")
    except OSError as e:
        raise RecordsError(f"{path}: cannot read ({e.strerror})") from e
    with f:
        reader = csv.DictReader(f)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise RecordsError(f"{path}: missing column(s) {missing}; expected a header with {list(COLUMNS)}")
        out = [_record(path, reader.line_num, row) for row in reader]
    if not out:
        raise RecordsError(f"{path}: no records after the header")
    return out


def _record(path: Path, line: int, row: dict[str, str]) -> Record:
    def number(col: str, lo: float, strict: bool) -> float:
        text = (row.get(col) or "").strip()
        try:
            v = float(text)
        except ValueError:
            raise RecordsError(f"{path}:{line}: {col} = {text!r} is not a number") from None
        if not math.isfinite(v) or v < lo or (strict and v == lo):
            raise RecordsError(f"{path}:{line}: {col} = {text} must be {'>' if strict else '>='} {lo:g}")
        return v

    size = (row.get("size") or "").strip()
    if size not in FIRE_SIZES_FU:
        raise RecordsError(f"{path}:{line}: size = {size!r}; expected one of {list(FIRE_SIZES_FU)}")
    hotspots = number("hotspots", 0, False)
    if hotspots != int(hotspots):
        raise RecordsError(f"{path}:{line}: hotspots = {row['hotspots']!r} must be an integer")
    return Record(size, int(hotspots), number("containment_s", 0, True), number("water_l", 0, False))
