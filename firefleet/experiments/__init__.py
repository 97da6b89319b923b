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
    "ablation": Missing("the hotspot detector variants (transformer vs colour/threshold), the rule-based and exact "
                        "distributors beside A*, and edge progression vs contours, each selectable in the eval harness"),
    "algorithms": "algorithms",
    "scalability": Missing("the one-fire-unit-per-agent scenario family (5 ... 3000 agents), total area fought in "
                           "2 000 steps, and the slope/R² fit"),
    "merge": Missing("a `firefleet train` run per merge strategy (Best-N, Hybrid-N, Weighted-N) built inside the "
                     "command; today experiments/merge_compare.py compares given runs (docs/results.md section 5)"),
    "adaptation": Missing("a training run with a 90° wind shift per strategy built inside the command; today "
                          "`firefleet eval --adaptation TRAIN_OUT` measures one given run (docs/results.md section 6)"),
}
