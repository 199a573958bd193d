"""Simulated tabletop world (MuJoCo): Cup and Fork tasks, a scripted multimodal base policy, outcome
reading and narration, task specs, dataset writer and closed-loop evaluation."""

import os

# Offscreen rendering without a display; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
