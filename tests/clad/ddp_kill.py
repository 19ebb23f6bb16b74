"""``clad-train`` under torchrun, with rank 0 killed (SIGKILL) right after one step: a lost rank.

``CLAD_KILL_AFTER=diffusion:5`` kills rank 0 once step 5 of the diffusion stage is done, after
that step's logging and before any later checkpoint; torchrun then stops the other rank. Used by
``test_ddp_resume.py`` (a script, not a test: torchrun runs it as ``tests/clad/ddp_kill.py ARGS``).
"""

from __future__ import annotations

import os
import signal

import clad.training.loop
from clad.commands.train import train

_after_step = clad.training.loop._after_step


def _after_step_then_die(run, stage_run, step, *args) -> float | None:
    logged = _after_step(run, stage_run, step, *args)
    where, at = os.environ["CLAD_KILL_AFTER"].split(":")
    if run.ctx.rank == 0 and stage_run.stage.name == where and step == int(at):
        os.kill(os.getpid(), signal.SIGKILL)
    return logged


if __name__ == "__main__":
    clad.training.loop._after_step = _after_step_then_die
    train()
