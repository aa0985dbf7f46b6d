"""The exceptions a run can end in; importable by the loop and the trainers alike (no cycle)."""
from __future__ import annotations

__all__ = ["TrainingDiverged", "Interrupted"]


class TrainingDiverged(RuntimeError):
    """The loss or the parameters became NaN/Inf; the last good checkpoint is kept."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run; the checkpoint of the last finished iteration is on disk."""

    def __init__(self, run_dir):
        super().__init__(f"interrupted; resume with: python -m nlc.run --resume {run_dir}")
        self.run_dir = run_dir
