"""Plans: T=64 absolute end-effector targets (pos 3, quat 4 as w,x,y,z, gripper opening 1) built from a
few timed waypoints with smooth (minimum-jerk-like) interpolation, as a scripted controller would."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.scene import MAX_OPENING, quat_yaw, yaw_quat

HORIZON = 64
ACTION_DIM = 8


@dataclass(frozen=True)
class Waypoint:
    step: int  # plan step at which the waypoint is reached
    pos: tuple[float, float, float]
    yaw: float
    opening: float

    @classmethod
    def current(cls, proprio: np.ndarray) -> Waypoint:
        """The measured state as the plan's step-0 waypoint."""
        return cls(0, tuple(float(v) for v in proprio[:3]), quat_yaw(proprio[3:7]), float(proprio[7]))


def wrap_grasp_yaw(yaw: float, reference: float) -> float:
    """A parallel gripper is symmetric under a half turn: pick the equivalent yaw nearest the reference."""
    return reference + (yaw - reference + math.pi / 2) % math.pi - math.pi / 2


def smoothstep(a: np.ndarray) -> np.ndarray:
    return a * a * a * (10 - 15 * a + 6 * a * a)


def plan_from_waypoints(start: Waypoint, waypoints: list[Waypoint], horizon: int = HORIZON) -> np.ndarray:
    """Interpolate from the start pose (step 0, the current state) through the waypoints; after the
    last waypoint the target is held. Returns float32 [horizon, 8]."""
    points = [start, *waypoints]
    steps = [p.step for p in points]
    if any(b <= a for a, b in zip(steps, steps[1:], strict=False)):
        raise ValueError(f"waypoint steps must increase strictly, got {steps}")
    plan = np.empty((horizon, ACTION_DIM), np.float32)
    for t in range(horizon):
        target_step = t + 1  # action t is the target for the state after step t
        seg = np.searchsorted(steps, target_step, side="left")
        if seg >= len(points):
            a, b, frac = points[-1], points[-1], 1.0
        else:
            a, b = points[max(seg - 1, 0)], points[seg]
            frac = 1.0 if b.step == a.step else (target_step - a.step) / (b.step - a.step)
        s = float(smoothstep(np.clip(frac, 0.0, 1.0)))
        pos = np.asarray(a.pos) + (np.asarray(b.pos) - np.asarray(a.pos)) * s
        yaw = a.yaw + (b.yaw - a.yaw) * s
        opening = np.clip(a.opening + (b.opening - a.opening) * s, 0.0, MAX_OPENING)
        plan[t, :3], plan[t, 3:7], plan[t, 7] = pos, yaw_quat(yaw), opening
    return plan


def top_down_grasp(start: Waypoint, xy: np.ndarray, z: float, yaw: float, opening: float, pre_z: float,
                   lift: float, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Move above the grasp point, descend with the fingers open, close, lift. Noise jitters the timing,
    the pre-grasp height (low ones sweep through the object on the way) and a lateral approach offset
    (the descent becomes diagonal and may push the object)."""
    n = lambda s: float(rng.normal(0.0, s * noise))  # noqa: E731 - noisy offset of scale s
    t_pre = int(np.clip(18 + round(n(1.5)), 14, 22))
    t_down = t_pre + int(np.clip(12 + round(n(1.5)), 9, 15))
    t_closed = t_down + 7
    t_up = int(np.clip(60 + round(n(2.0)), t_closed + 12, HORIZON - 1))
    above = np.asarray(xy) + np.array([n(0.012), n(0.012)])
    return plan_from_waypoints(start, [
        Waypoint(t_pre, (*above, pre_z + n(0.02)), yaw, opening),
        Waypoint(t_down, (*xy, z), yaw, opening),
        Waypoint(t_closed, (*xy, z), yaw, 0.0),
        Waypoint(t_up, (*xy, z + lift + n(0.015)), yaw, 0.0),
    ])
