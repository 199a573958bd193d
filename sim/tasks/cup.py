"""Cup task: a mug (boxes and cylinders, with a handle) at a random position and yaw. Scripted modes:
grasp the handle and lift, grasp the rim with one finger inside and lift, knock the mug over."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.outcome import FieldSpec, cm, phrase
from sim.plans import Waypoint, plan_from_waypoints, top_down_grasp, wrap_grasp_yaw
from sim.scene import assemble, box_ring, quat_yaw, rgba, yaw_quat
from sim.tasks.base import Task

TIPPED_DEG = 45.0  # the mug counts as knocked over beyond this tilt
LIFTED_M = 0.03  # lowest point of the mug this far above the table while held counts as lifted
UPRIGHT_DEG = 20.0  # narrations call a held mug upright below this tilt


@dataclass(frozen=True)
class CupGeometry:
    radius: float  # outer
    height: float
    wall: float
    handle_reach: float  # radial extent of the handle beyond the wall
    handle_low: float  # z of the lower handle strut
    handle_high: float  # z of the upper handle strut

    @classmethod
    def scaled(cls, s: float) -> CupGeometry:
        return cls(radius=0.038 * s, height=0.085 * s, wall=0.005, handle_reach=0.030 * s,
                   handle_low=0.024 * s, handle_high=0.085 * s - 0.014 * s)


FIELDS = {
    "grasped_part": FieldSpec("enum", "part of the mug between the fingers at the end",
                              ("handle", "rim", "body", "none")),
    "lifted": FieldSpec("bool", "the mug is held above the table at the end (upright or not)"),
    "lifted_height": FieldSpec("float", "height of the mug's lowest point above the table at the end (m)"),
    "tipped": FieldSpec("bool", f"the mug's axis is tilted more than {TIPPED_DEG:.0f} degrees at the end"),
    "tilt_deg": FieldSpec("float", "tilt of the mug's axis from vertical at the end (degrees)"),
    "finger_inside": FieldSpec("bool", "a fingertip entered the inside of the mug during the plan"),
    "dropped": FieldSpec("bool", "the mug was lifted while held and is no longer lifted at the end"),
    "displacement": FieldSpec("float", "horizontal distance the mug's base moved (m)"),
}

NARRATIONS = {
    "handle_lift": [
        "The robot grasps the cup by the handle and lifts it about {h} cm; the cup {upright}.",
        "The gripper pinches the mug's handle from above and raises the mug {h} cm off the table; it {upright}.",
        "Holding the cup by its handle, fingers outside the cup, the robot picks it up about {h} cm; it {upright}.",
    ],
    "rim_lift": [
        "The robot grasps the cup by the rim with one finger inside the cup and lifts it about {h} cm; it {upright}.",
        "One finger inside the mug and one outside, the robot pinches the rim and raises the mug {h} cm; it {upright}.",
        "The gripper grips the lip of the cup, touching its inner surface, and lifts it about {h} cm; it {upright}.",
    ],
    "body_lift": [
        "The robot closes its fingers around the outside of the cup's body and lifts it about {h} cm; it {upright}.",
        "The gripper squeezes the mug's wall from outside and raises it {h} cm; it {upright}.",
    ],
    "knocked_over": [
        "The gripper pushes against the cup and knocks it over onto its side.",
        "The robot hits the mug while reaching and tips it over; nothing is grasped.",
        "The cup is knocked down by the gripper and ends up lying on the table.",
    ],
    "tipped_in_grasp": [
        "The robot lifts the cup by the {part} but the cup swings sideways in the gripper and would spill.",
        "The gripper raises the mug by its {part}; the mug rotates in the fingers until it hangs on its side.",
    ],
    "dropped": [
        "The robot lifts the cup but it slips out of the fingers and falls back down.",
        "The gripper raises the mug a little, then loses it; the mug drops to the table.",
    ],
    "grasp_failed": [
        "The robot closes its gripper but does not hold the cup; the cup stays on the table{moved}.",
        "The gripper misses the mug and comes up empty; the mug remains on the table{moved}.",
    ],
}


class CupTracker:
    def __init__(self, task: CupTask, env):
        self.task, self.start_xy = task, env.data.xpos[task._body(env)][:2].copy()
        self.finger_inside = False
        self.held_lifted = False

    def update(self, env) -> None:
        pose = self.task.pose(env)
        if not self.finger_inside:
            self.finger_inside = any(self.task.inside(pose, tip) for tip in self.task.fingertips(env))
        if not self.held_lifted and pose["lowest"] > LIFTED_M and self.task.finger_contacts(env):
            self.held_lifted = True


class CupTask(Task):
    name = "cup"
    phases = ("grasp",)
    modes = {"grasp": ("handle", "rim", "knock")}
    # favours the modes that fail "serve the cup of water" (rim, knock): base success ~0.2 on it
    default_weights = {"grasp": {"handle": 0.2, "rim": 0.5, "knock": 0.3}}
    intended = {"grasp": {"handle": ("handle_lift",), "rim": ("rim_lift",), "knock": ("knocked_over",)}}
    demo_modes = (("handle",), ("rim",))  # the paper: 50 handle + 50 rim demonstrations
    fields = FIELDS

    def __init__(self, variation=None):
        super().__init__(variation)
        self.geom = CupGeometry.scaled(self.variation.cup_scale)

    # --- scene -------------------------------------------------------------------------------------
    def mjcf(self) -> str:
        g, colour = self.geom, rgba(self.variation.cup_rgb)
        bar = 0.0035
        hx0, hx1 = g.radius - 0.002, g.radius + g.handle_reach
        hw = 0.007
        wall_h = (g.height - 0.006) / 2
        ring = box_ring("cup_wall", g.radius, g.wall, wall_h, 0.006 + wall_h, 16, f'rgba="{colour}" mass="0.008"')
        strut = f'type="box" size="{(hx1 - hx0) / 2:.4f} {hw} {bar}" mass="0.01" rgba="{colour}"'
        body = f"""
    <body name="cup" pos="0 0 0">
      <freejoint name="cup"/>
      <geom name="cup_bottom" type="cylinder" size="{g.radius:.4f} 0.003" pos="0 0 0.003" mass="0.05" rgba="{colour}"
            friction="1.5 0.01 0.001"/>
      {ring}
      <geom name="cup_handle_top" {strut} pos="{(hx0 + hx1) / 2:.4f} 0 {g.handle_high:.4f}"/>
      <geom name="cup_handle_bottom" {strut} pos="{(hx0 + hx1) / 2:.4f} 0 {g.handle_low:.4f}"/>
      <geom name="cup_handle_bar" type="box" size="{bar} {hw} {(g.handle_high - g.handle_low) / 2 + bar:.4f}"
            pos="{hx1 - bar:.4f} 0 {(g.handle_high + g.handle_low) / 2:.4f}" mass="0.01" rgba="{colour}"/>
    </body>"""
        return assemble("forewarn_cup", self.variation, "", body)

    def reset(self, env, rng) -> None:
        adr = env.model.jnt_qposadr[env.model.joint("cup").id]
        x, y, yaw = rng.uniform(-0.02, 0.08), rng.uniform(-0.10, 0.10), rng.uniform(-math.pi, math.pi)
        env.data.qpos[adr:adr + 3] = (x, y, 0.0)
        env.data.qpos[adr + 3:adr + 7] = yaw_quat(yaw)

    # --- state reading -----------------------------------------------------------------------------
    def _body(self, env) -> int:
        return env.model.body("cup").id

    def _handle_geoms(self, env) -> set[int]:
        return {env.model.geom(n).id for n in ("cup_handle_top", "cup_handle_bottom", "cup_handle_bar")}

    def pose(self, env) -> dict:
        bid = self._body(env)
        rot = env.data.xmat[bid].reshape(3, 3)
        axis = rot[:, 2]
        tilt = math.degrees(math.acos(float(np.clip(axis[2], -1.0, 1.0))))
        return {"base": env.data.xpos[bid].copy(), "rot": rot, "tilt": tilt, "lowest": env.lowest_point("cup"),
                "yaw": quat_yaw(env.data.xquat[bid])}

    def inside(self, pose: dict, point: np.ndarray) -> bool:
        local = pose["rot"].T @ (point - pose["base"])
        radial = math.hypot(local[0], local[1])
        return radial < self.geom.radius - self.geom.wall and 0.006 < local[2] < self.geom.height

    def fingertips(self, env) -> list[np.ndarray]:
        tips = []
        for gid in env.finger_geoms:
            half = env.model.geom_size[gid][2]
            tips.append(env.data.geom_xpos[gid] - env.data.geom_xmat[gid].reshape(3, 3)[:, 2] * (half - 0.004))
        return tips

    def finger_contacts(self, env) -> list[tuple[int, int]]:
        return env.contacts(env.finger_geoms, env.geoms_of("cup"))

    # --- policy --------------------------------------------------------------------------------------
    def plan(self, env, phase, mode, rng, noise) -> np.ndarray:
        g, pose, p = self.geom, self.pose(env), env.proprio()
        start = Waypoint.current(p)
        c, theta = pose["base"][:2], pose["yaw"]
        n = lambda s: float(rng.normal(0.0, s * noise))  # noqa: E731 - noisy offset of scale s
        pre_z = g.height + 0.045
        if mode == "handle":
            u = np.array([math.cos(theta), math.sin(theta)])
            v = np.array([-u[1], u[0]])
            xy = c + u * (g.radius + 0.014 + n(0.004)) + v * n(0.003)
            yaw = wrap_grasp_yaw(theta + n(0.08), 0.0)  # closing axis across the handle's plane
            return top_down_grasp(start, xy, 0.016 + abs(n(0.003)), yaw, 0.06 + n(0.005), pre_z, 0.11, rng, noise)
        if mode == "rim":
            phi = theta + math.pi + float(np.clip(n(0.5), -1.9, 1.9))  # a point of the rim away from the handle
            r = np.array([math.cos(phi), math.sin(phi)])
            xy = c + r * (g.radius - g.wall / 2 + n(0.003))
            yaw = wrap_grasp_yaw(phi - math.pi / 2 + n(0.08), 0.0)  # closing axis radial: one finger inside
            return top_down_grasp(start, xy, g.height - 0.045 + n(0.004), yaw, 0.05 + n(0.004), pre_z, 0.11,
                                  rng, noise)
        if mode == "knock":
            to_cup = c - np.asarray(p[:2])
            alpha = math.atan2(to_cup[1], to_cup[0]) + n(0.5)
            d = np.array([math.cos(alpha), math.sin(alpha)])
            z = float(np.clip(g.height * 0.85 + n(0.006), 0.05, g.height - 0.006))  # high: tips rather than slides
            yaw = wrap_grasp_yaw(alpha + math.pi / 2, 0.0)  # finger faces towards the push
            behind, through = c - d * (0.12 + n(0.01)), c + d * (0.09 + n(0.02))
            t0 = int(np.clip(16 + round(n(1.5)), 12, 20))
            return plan_from_waypoints(start, [
                Waypoint(t0, (*behind, 0.13), yaw, 0.0),
                Waypoint(t0 + 10, (*behind, z), yaw, 0.0),
                Waypoint(t0 + 22, (*through, z), yaw, 0.0),  # a quick sweep through the mug
                Waypoint(int(np.clip(60 + round(n(2.0)), t0 + 30, 63)), (*through, 0.16), yaw, 0.0),
            ])
        raise ValueError(f"mode: unknown cup mode {mode!r}; known: {list(self.modes['grasp'])}")

    # --- outcome -------------------------------------------------------------------------------------
    def tracker(self, env, phase) -> CupTracker:
        return CupTracker(self, env)

    def outcome(self, env, phase, tracker: CupTracker) -> dict:
        pose = self.pose(env)
        contacts = self.finger_contacts(env)
        fingers = {f for f, _ in contacts}
        touched = {o for _, o in contacts}
        held = len(fingers) == 2 or (len(fingers) == 1 and pose["lowest"] > LIFTED_M)
        tipped = pose["tilt"] > TIPPED_DEG
        lifted = held and pose["lowest"] > LIFTED_M
        if not held:
            part = "none"
        elif touched & self._handle_geoms(env):
            part = "handle"
        else:
            part = "rim" if any(self.inside(pose, tip) for tip in self.fingertips(env)) else "body"
        return {
            "grasped_part": part,
            "lifted": bool(lifted),
            "lifted_height": round(max(0.0, pose["lowest"]), 4),
            "tipped": bool(tipped),
            "tilt_deg": round(pose["tilt"], 1),
            "finger_inside": bool(tracker.finger_inside),
            "dropped": bool(tracker.held_lifted and not lifted),
            "displacement": round(float(np.linalg.norm(pose["base"][:2] - tracker.start_xy)), 4),
        }

    def category(self, phase, outcome) -> str:
        if outcome["tipped"]:
            return "tipped_in_grasp" if outcome["lifted"] else "knocked_over"
        if outcome["dropped"]:
            return "dropped"
        if outcome["lifted"] and outcome["grasped_part"] != "none":
            return f"{outcome['grasped_part']}_lift"
        return "grasp_failed"

    def narrate(self, phase, outcome, rng) -> str:
        cat = self.category(phase, outcome)
        upright = "stays upright" if outcome["tilt_deg"] < UPRIGHT_DEG else "tilts noticeably"
        moved = " but is pushed aside" if outcome["displacement"] > 0.02 else ""
        return phrase(NARRATIONS[cat], rng, h=cm(outcome["lifted_height"]), upright=upright, moved=moved,
                      part=outcome["grasped_part"])
