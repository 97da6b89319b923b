"""`firefleet experiment NAME`: one command per result of the paper (issue 11).

Each experiment is a module with `add_arguments(parser)` and `run(args, out) -> Section`;
the registry below names them. Shared output (`output.py`): OUT/<name>.csv, PNG plots,
OUT/<name>.md, and, with --results-md, the marked section of docs/results.md replaced in
place. An experiment that cannot be measured yet is registered as `Missing`: the command
exits 2 saying what it needs, instead of writing numbers that pretend.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Missing:
    """An experiment not implemented yet, and what it needs."""

    needs: str


# name -> module under firefleet.experiments, or Missing
EXPERIMENTS: dict[str, str | Missing] = {
    "containment": "containment",
    "ablation": "ablation",
    "algorithms": "algorithms",
    "scalability": "scalability",
    "merge": "merge",
    "adaptation": "adaptation",
}
