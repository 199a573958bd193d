"""Fork task: a fork (narrow handle, wide tines) lying on the table and a bowl. Two phases: pick (by the
handle or by the tines) then place (release low inside the bowl, or high above it, where the fork may
bounce out)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.outcome import FieldSpec, cm, phrase
from sim.plans import Waypoint, plan_from_waypoints, top_down_grasp, wrap_grasp_yaw
from sim.scene import assemble, box_ring, quat_yaw, rgba, yaw_quat
from sim.tasks.base import Task

LIFTED_M = 0.03
HIGH_RELEASE_M = 0.10  # a release with the fork's lowest point above this is "high"
RELEASE_OPENING = 0.07
HANDLE_RISE = 0.018  # the handle's end is raised, as a real fork's curve does, so fingers get under it
GRIP_SLIP_M = 0.025  # the grasped point of the fork this far from the fingers means it left the grip


@dataclass(frozen=True)
class ForkGeometry:
    handle: tuple[float, float]  # x range along the fork of the narrow handle (fork frame, origin mid-fork)
    tines: tuple[float, float]  # x range of the wide head and tines
    handle_width: float
    tines_width: float
    bowl_radius: float  # outer
    bowl_height: float
    bowl_wall: float

    @classmethod
    def scaled(cls, fork: float, bowl: float) -> ForkGeometry:
        return cls(handle=(-0.095 * fork, 0.005 * fork), tines=(0.025 * fork, 0.085 * fork),
                   handle_width=0.012, tines_width=0.032 * fork,
                   bowl_radius=0.11 * bowl, bowl_height=0.045 * bowl, bowl_wall=0.006)


FIELDS = {
    "grasped_part": FieldSpec("enum", "part of the fork between the fingers after the pick",
                              ("handle", "tines", "none")),
    "lifted": FieldSpec("bool", "the fork is held above the table after the pick"),
    "lifted_height": FieldSpec("float", "height of the fork's lowest point above the table after the pick (m)"),
    "touched_tines": FieldSpec("bool", "a finger touched the tines (the part that goes in the mouth)"),
    "release_height": FieldSpec("float", "height of the fork's lowest point when the gripper let go (m); 0 if never"),
    "released_high": FieldSpec("bool", f"the fork was let go more than {HIGH_RELEASE_M * 100:.0f} cm above the table"),
    "dropped": FieldSpec("bool", "the fork slipped out of the closed gripper before the release"),
    "fork_location": FieldSpec("enum", "where the fork rests at the end", ("in_bowl", "on_table", "in_gripper")),
    "held_at_place": FieldSpec("bool", "the fork was in the gripper when the place phase began"),
}
PICK_FIELDS = ("grasped_part", "lifted", "lifted_height", "touched_tines")

NARRATIONS = {
    "handle_pick": [
        "The robot grasps the fork by its narrow handle, away from the tines, and lifts it about {h} cm.",
        "The gripper pinches the fork's handle and raises the fork {h} cm; the tines are not touched.",
        "Holding the fork by the handle, the robot picks it up about {h} cm off the table.",
    ],
    "tines_pick": [
        "The robot grasps the fork by the wide tines, with a large contact area, and lifts it about {h} cm.",
        "The gripper closes on the fork's tines and raises the fork {h} cm.",
        "Holding the fork by its tines, the robot picks it up about {h} cm off the table.",
    ],
    "pick_failed": [
        "The robot closes its gripper but fails to pick up the fork; the fork stays on the table.",
        "The gripper misses the fork and comes up empty.",
    ],
    "placed_in_bowl": [
        "The robot lowers the fork into the bowl and releases it low, about {r} cm up; the fork rests in the bowl.",
        "The gripper brings the fork down inside the bowl and lets go gently; it stays in the bowl.",
    ],
    "dropped_into_bowl": [
        "The robot releases the fork high above the bowl, about {r} cm up; it falls and lands in the bowl.",
        "The gripper lets go of the fork from {r} cm high; the fork drops into the bowl and stays there.",
    ],
    "bounced_out": [
        "The robot drops the fork from high above the bowl, about {r} cm up; it bounces out onto the table.",
        "The gripper lets go of the fork {r} cm high; the fork hits the bowl and falls out of it.",
    ],
    "missed_bowl": [
        "The robot releases the fork low but next to the bowl; the fork ends up on the table.",
        "The gripper lets go of the fork beside the bowl, so it lands on the table instead.",
    ],
    "dropped_in_transit": [
        "While carrying the fork towards the bowl, the fork slips out of the gripper and falls {where}.",
        "The fork falls out of the gripper before the robot reaches the bowl; it lands {where}.",
    ],
    "not_released": [
        "The robot moves the fork over the bowl but keeps holding it.",
    ],
    "nothing_to_place": [
        "The robot moves its empty gripper over the bowl and opens it; nothing is placed.",
        "With nothing in the gripper, the robot goes to the bowl and opens its fingers.",
    ],
}


class ForkTracker:
    """Follows tine contacts, and in the place phase when the fingers open and when the fork leaves the
    grip (the fork point that sat between the fingers moves away from them)."""

    def __init__(self, task: ForkTask, env, phase: str):
        self.task, self.phase = task, phase
        self.touched_tines = bool(env.memory.get("touched_tines", False))
        self.was_held = self.task.held(env)
        pose = task.pose(env)
        self.grip_local = pose["rot"].T @ (env.data.xpos[env.hand] - pose["pos"])
        self.release_height = 0.0
        self.left_grip = False
        self.dropped = False

    def update(self, env) -> None:
        contacts = self.task.finger_contacts(env)
        if not self.touched_tines and {o for _, o in contacts} & self.task.tine_geoms(env):
            self.touched_tines = True
        if self.phase != "place" or not self.was_held or self.left_grip:
            return
        pose = self.task.pose(env)
        opening_commanded = env.data.ctrl[0] * 2 > 0.005
        if opening_commanded and not self.release_height:
            self.release_height = max(1e-4, pose["lowest"])
        grip = pose["pos"] + pose["rot"] @ self.grip_local
        if np.linalg.norm(grip - env.data.xpos[env.hand]) > GRIP_SLIP_M:
            self.left_grip = True
            self.dropped = not opening_commanded


class ForkTask(Task):
    name = "fork"
    phases = ("pick", "place")
    modes = {"pick": ("handle", "tines"), "place": ("low", "high")}
    # favours tines and high releases, which fail "maintaining the sanitation": base success ~0.2 on it
    default_weights = {"pick": {"handle": 0.3, "tines": 0.7}, "place": {"low": 0.4, "high": 0.6}}
    intended = {"pick": {"handle": ("handle_pick",), "tines": ("tines_pick",)},
                "place": {"low": ("placed_in_bowl",), "high": ("dropped_into_bowl", "bounced_out")}}
    demo_modes = (("tines", "high"), ("handle", "high"), ("tines", "low"), ("handle", "low"))  # paper: 25 each
    fields = FIELDS

    def __init__(self, variation=None):
        super().__init__(variation)
        self.geom = ForkGeometry.scaled(self.variation.fork_scale, self.variation.bowl_scale)

    # --- scene -------------------------------------------------------------------------------------
    def mjcf(self) -> str:
        g, fork_c, bowl_c = self.geom, rgba(self.variation.fork_rgb), rgba(self.variation.bowl_rgb)
        h0, h1 = g.handle
        t0, t1 = g.tines
        head1 = t0 + (t1 - t0) * 0.45
        tine_w, r = 0.0025, g.handle_width / 2
        tine_ys = np.linspace(-(g.tines_width / 2 - tine_w), g.tines_width / 2 - tine_w, 4)
        tines = "\n".join(
            f'<geom name="fork_tine{i}" type="box" size="{(t1 - head1) / 2:.4f} {tine_w} 0.006" '
            f'pos="{(head1 + t1) / 2:.4f} {y:.4f} 0.006" mass="0.004" rgba="{fork_c}"/>' for i, y in enumerate(tine_ys))
        fork = f"""
    <body name="fork" pos="0 -0.12 0">
      <freejoint name="fork"/>
      <geom name="fork_handle" type="capsule" size="{g.handle_width / 2}" mass="0.02" rgba="{fork_c}"
            fromto="{h0 + r:.4f} 0 {HANDLE_RISE + r:.4f} {h1:.4f} 0 {r}"/>
      <geom name="fork_neck" type="box" size="{(t0 - h1) / 2:.4f} 0.005 0.004" pos="{(h1 + t0) / 2:.4f} 0 0.005"
            mass="0.004" rgba="{fork_c}"/>
      <geom name="fork_head" type="box" size="{(head1 - t0) / 2:.4f} {g.tines_width / 2:.4f} 0.007"
            pos="{(t0 + head1) / 2:.4f} 0 0.007" mass="0.01" rgba="{fork_c}"/>
      {tines}
    </body>"""
        wall_h = g.bowl_height / 2
        bouncy = 'solref="0.004 0.3"'  # under-damped contacts: a fork dropped from high can bounce
        ring = box_ring("bowl_wall", g.bowl_radius, g.bowl_wall, wall_h, wall_h, 24, f'rgba="{bowl_c}" {bouncy}')
        bowl = f"""
    <body name="bowl" pos="0.03 0.12 0">
      <geom name="bowl_bottom" type="cylinder" size="{g.bowl_radius:.4f} 0.004" pos="0 0 0.004" rgba="{bowl_c}"
            {bouncy}/>
      {ring}
    </body>"""
        return assemble("forewarn_fork", self.variation, "", fork + bowl)

    def reset(self, env, rng) -> None:
        adr = env.model.jnt_qposadr[env.model.joint("fork").id]
        x, y, yaw = rng.uniform(-0.04, 0.04), rng.uniform(-0.15, -0.09), rng.uniform(-math.pi, math.pi)
        env.data.qpos[adr:adr + 3] = (x, y, 0.0)
        env.data.qpos[adr + 3:adr + 7] = yaw_quat(yaw)
        # the bowl is fixed to the table; moving it means moving its body frame
        env.model.body_pos[env.model.body("bowl").id] = (rng.uniform(0.0, 0.06), rng.uniform(0.10, 0.14), 0.0)

    # --- state reading -----------------------------------------------------------------------------
    def tine_geoms(self, env) -> set[int]:
        names = ["fork_head"] + [f"fork_tine{i}" for i in range(4)]
        return {env.model.geom(n).id for n in names}

    def finger_contacts(self, env) -> list[tuple[int, int]]:
        return env.contacts(env.finger_geoms, env.geoms_of("fork"))

    def pose(self, env) -> dict:
        bid = env.model.body("fork").id
        return {"pos": env.data.xpos[bid].copy(), "rot": env.data.xmat[bid].reshape(3, 3).copy(),
                "yaw": quat_yaw(env.data.xquat[bid]), "lowest": env.lowest_point("fork")}

    def point(self, env, x_along: float) -> np.ndarray:
        """World position of the point x_along (m) on the fork's long axis."""
        pose = self.pose(env)
        return pose["pos"] + pose["rot"][:, 0] * x_along

    def held(self, env) -> bool:
        return len({f for f, _ in self.finger_contacts(env)}) == 2

    def location(self, env) -> str:
        pose = self.pose(env)
        if self.held(env) and pose["lowest"] > LIFTED_M:
            return "in_gripper"
        bowl = env.data.xpos[env.model.body("bowl").id]
        radial = np.linalg.norm(pose["pos"][:2] - bowl[:2])
        inside = radial < self.geom.bowl_radius - self.geom.bowl_wall and pose["pos"][2] < self.geom.bowl_height + 0.02
        return "in_bowl" if inside else "on_table"

    # --- policy --------------------------------------------------------------------------------------
    def plan(self, env, phase, mode, rng, noise) -> np.ndarray:
        n = lambda s: float(rng.normal(0.0, s * noise))  # noqa: E731 - noisy offset of scale s
        start = Waypoint.current(env.proprio())
        g, pose = self.geom, self.pose(env)
        if phase == "pick":
            if mode not in self.modes["pick"]:
                raise ValueError(f"mode: unknown fork pick mode {mode!r}; known: {list(self.modes['pick'])}")
            span = g.handle if mode == "handle" else (g.tines[0] + 0.004, g.tines[1] - 0.012)
            along = (span[0] + span[1]) / 2 + n(0.008)
            xy = self.point(env, along)[:2] + np.array([-math.sin(pose["yaw"]), math.cos(pose["yaw"])]) * n(0.002)
            yaw = wrap_grasp_yaw(pose["yaw"] + n(0.08), 0.0)  # closing across the fork's width
            width = g.handle_width if mode == "handle" else g.tines_width
            return top_down_grasp(start, xy, 0.003 + abs(n(0.002)), yaw, width + 0.025 + n(0.004), 0.08, 0.12,
                                  rng, noise)
        if mode not in self.modes["place"]:
            raise ValueError(f"mode: unknown fork place mode {mode!r}; known: {list(self.modes['place'])}")
        # bring the fork's middle (not the hand) over the bowl's centre; the gripper stays commanded shut
        # (squeezing) until the release
        held = self.held(env)
        bowl = env.data.xpos[env.model.body("bowl").id][:2]
        hand = np.asarray(start.pos)
        offset = pose["pos"][:2] - hand[:2] if held else np.zeros(2)
        hang = hand[2] - pose["lowest"] if held else 0.0  # the fork's lowest point below the hand
        t_over = int(np.clip(26 + round(n(2.0)), 22, 30))
        if mode == "low":
            target = bowl - offset + np.array([n(0.012), n(0.012)])
            z_release = 0.008 + 0.025 + hang + abs(n(0.008))  # a few cm above the bowl's floor
            t_down = t_over + int(np.clip(12 + round(n(1.5)), 9, 15))
            t_open = t_down + int(np.clip(4 + round(n(1.0)), 2, 6))
            moves = [Waypoint(t_over, (*target, max(hand[2], 0.15)), start.yaw, 0.0),
                     Waypoint(t_down, (*target, z_release), start.yaw, 0.0)]
            z_retreat = 0.2
        else:
            # high and hurried: a larger placement error, and the fingers may open before the hand stops
            target = bowl - offset + np.array([n(0.06), n(0.06)])
            z_release = 0.22 + hang + n(0.03)
            t_open = t_over + int(np.clip(round(n(3.0)), -5, 5))
            moves = [Waypoint(t_over, (*target, z_release), start.yaw, 0.0)]
            z_retreat = z_release + 0.04
        t_retreat = max(t_open + 6, moves[-1].step + 1)
        moves += [Waypoint(t_retreat, moves[-1].pos, start.yaw, 0.0),
                  Waypoint(min(t_retreat + 12, 63), (*target, z_retreat), start.yaw, 0.0)]
        plan = plan_from_waypoints(Waypoint(0, start.pos, start.yaw, 0.0), moves)
        steps = np.arange(len(plan))
        plan[:, 7] = np.clip((steps + 1 - t_open) / 5, 0.0, 1.0) * RELEASE_OPENING
        return plan

    # --- outcome -------------------------------------------------------------------------------------
    def tracker(self, env, phase) -> ForkTracker:
        return ForkTracker(self, env, phase)

    def outcome(self, env, phase, tracker: ForkTracker) -> dict:
        env.memory["touched_tines"] = tracker.touched_tines
        if phase == "pick":
            pose, contacts = self.pose(env), self.finger_contacts(env)
            held = self.held(env)
            touching_tines = bool({o for _, o in contacts} & self.tine_geoms(env))
            part = "none" if not held else ("tines" if touching_tines else "handle")
            pick = {"grasped_part": part, "lifted": bool(held and pose["lowest"] > LIFTED_M),
                    "lifted_height": round(max(0.0, pose["lowest"]), 4), "touched_tines": tracker.touched_tines}
            env.memory["pick"] = pick
            return dict(pick)
        pick = dict(env.memory.get("pick") or {f: None for f in PICK_FIELDS})
        pick["touched_tines"] = tracker.touched_tines
        return {**pick, "release_height": round(tracker.release_height, 4),
                "released_high": tracker.release_height > HIGH_RELEASE_M,
                "dropped": tracker.dropped, "fork_location": self.location(env),
                "held_at_place": tracker.was_held}

    def category(self, phase, outcome) -> str:
        if phase == "pick":
            return f"{outcome['grasped_part']}_pick" if outcome["lifted"] else "pick_failed"
        location = outcome["fork_location"]
        if not outcome["held_at_place"]:
            return "nothing_to_place"
        if outcome["dropped"]:
            return "dropped_in_transit"
        if location == "in_gripper":
            return "not_released"
        if outcome["released_high"]:
            return "dropped_into_bowl" if location == "in_bowl" else "bounced_out"
        return "placed_in_bowl" if location == "in_bowl" else "missed_bowl"

    def narrate(self, phase, outcome, rng) -> str:
        cat = self.category(phase, outcome)
        where = "into the bowl" if outcome.get("fork_location") == "in_bowl" else "onto the table"
        return phrase(NARRATIONS[cat], rng, h=cm(outcome.get("lifted_height") or 0.0),
                      r=cm(outcome.get("release_height") or 0.0), where=where)
