"""PDPP: CLAD's diffusion model without the constraint branch (no VAE, no f), a baseline.

Its stages are the task classifier, then the diffusion model; at test time the paper gives it,
as every baseline, the ground-truth first and last actions.
"""

from __future__ import annotations

from clad.planners.clad.planner import CladPlanner


class PdppPlanner(CladPlanner):
    constraint = False
    gt_ends = True

    @property
    def label(self) -> str:
        return "PDPP"
