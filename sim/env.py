"""The tabletop environment: one MuJoCo model per task scene, 15 Hz control of the mocap gripper,
64x64 front and wrist cameras, execution of whole plans with outcome reading, and state snapshots
(for the oracle, which tries candidate plans from a copy of the current state). Importing the sim
package (which this module's import does first) sets MUJOCO_GL."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.scene import CAMERAS, HOME_POS, IMAGE_SIZE, MAX_OPENING, SUBSTEPS, SceneVariation
from sim.tasks import make_task
from sim.tasks.base import Task

START_OPENING = 0.04
_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass
class Segment:
    """One executed plan. images/proprio hold the observation before each action (obs[t] <-> actions[t])."""

    phase: str
    actions: np.ndarray  # float32 [T, 8]
    outcome: dict
    category: str
    images: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> uint8 [T, H, W, 3] when recorded
    proprio: np.ndarray | None = None  # float32 [T, 8] when recorded


@dataclass
class Snapshot:
    physics: np.ndarray
    memory: dict


class TabletopEnv:
    def __init__(self, task: str | Task, variation: SceneVariation | None = None):
        self.task = make_task(task, variation) if isinstance(task, str) else task
        self.model = mujoco.MjModel.from_xml_string(self.task.mjcf())
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self.hand = self.model.body("hand").id
        self._hand_qpos = self.model.jnt_qposadr[self.model.joint("hand").id]
        self._fingers = [self.model.jnt_qposadr[self.model.joint(n).id] for n in ("finger_left", "finger_right")]
        self._body_geoms: dict[str, set[int]] = {}
        self.finger_geoms = {self.model.geom(n).id for n in ("finger_left", "finger_right")}
        # what the task remembers across phases of one episode (e.g. which part the fork was picked by)
        self.memory: dict = {}
        self.rng = np.random.default_rng(0)

    # --- episode control -------------------------------------------------------------------------
    def reset(self, seed: int | np.random.SeedSequence) -> None:
        """Seeded reset: gripper at home, objects at a random pose drawn from the seed."""
        self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._hand_qpos:self._hand_qpos + 3] = HOME_POS
        self.data.qpos[self._hand_qpos + 3:self._hand_qpos + 7] = (1, 0, 0, 0)
        self.data.mocap_pos[0], self.data.mocap_quat[0] = HOME_POS, (1, 0, 0, 0)
        for adr in self._fingers:
            self.data.qpos[adr] = START_OPENING / 2
        self.data.ctrl[:] = START_OPENING / 2
        self.memory = {}
        self.task.reset(self, self.rng)
        mujoco.mj_forward(self.model, self.data)

    def snapshot(self) -> Snapshot:
        state = np.empty(mujoco.mj_stateSize(self.model, _STATE))
        mujoco.mj_getState(self.model, self.data, state, _STATE)
        return Snapshot(state, copy.deepcopy(self.memory))

    def restore(self, snap: Snapshot) -> None:
        mujoco.mj_setState(self.model, self.data, snap.physics, _STATE)
        mujoco.mj_forward(self.model, self.data)
        self.memory = copy.deepcopy(snap.memory)

    # --- sensing ---------------------------------------------------------------------------------
    def proprio(self) -> np.ndarray:
        """Measured end-effector position, quaternion (w,x,y,z; w >= 0) and finger opening."""
        quat = self.data.xquat[self.hand].copy()
        if quat[0] < 0:
            quat = -quat
        opening = sum(self.data.qpos[adr] for adr in self._fingers)
        return np.concatenate([self.data.xpos[self.hand], quat, [opening]]).astype(np.float32)

    def render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE, IMAGE_SIZE)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def observe(self) -> dict:
        """The observation as the steering service takes it: {"images": {cam: uint8 HxWx3}, "proprio": [8]}."""
        return {"images": {cam: self.render(cam) for cam in CAMERAS}, "proprio": self.proprio()}

    def contacts(self, geoms_a: set[int], geoms_b: set[int]) -> list[tuple[int, int]]:
        """Active contacts between the two geom sets, as (geom in a, geom in b)."""
        pairs = []
        for c in self.data.contact[: self.data.ncon]:
            if c.geom1 in geoms_a and c.geom2 in geoms_b:
                pairs.append((c.geom1, c.geom2))
            elif c.geom2 in geoms_a and c.geom1 in geoms_b:
                pairs.append((c.geom2, c.geom1))
        return pairs

    def geoms_of(self, body: str) -> set[int]:
        if body not in self._body_geoms:
            bid = self.model.body(body).id
            self._body_geoms[body] = {g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == bid}
        return self._body_geoms[body]

    def lowest_point(self, body: str) -> float:
        """World z of the body's lowest surface point (boxes, capsules, cylinders, spheres)."""
        lowest = np.inf
        for g in self.geoms_of(body):
            size, up = self.model.geom_size[g], np.abs(self.data.geom_xmat[g][6:9])  # |R[2, :]|
            kind = self.model.geom_type[g]
            if kind == mujoco.mjtGeom.mjGEOM_BOX:
                drop = up @ size
            elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                drop = up[2] * size[1] + size[0]
            elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                drop = up[2] * size[1] + size[0] * np.sqrt(max(0.0, 1.0 - up[2] ** 2))
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                drop = size[0]
            else:
                raise ValueError(f"lowest_point: geom type {kind} of body {body!r} is not handled")
            lowest = min(lowest, float(self.data.geom_xpos[g][2] - drop))
        return lowest

    # --- acting ----------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Apply one 15 Hz action: absolute EE pose target + gripper opening."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (8,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action: expected 8 finite numbers, got shape {action.shape}")
        quat = action[3:7]
        norm = np.linalg.norm(quat)
        if norm < 1e-6:
            raise ValueError("action: quaternion part has zero norm")
        self.data.mocap_pos[0], self.data.mocap_quat[0] = action[:3], quat / norm
        self.data.ctrl[:] = np.clip(action[7], 0.0, MAX_OPENING) / 2
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)

    def execute(self, plan: np.ndarray, phase: str, record: bool = False) -> Segment:
        """Run a whole plan, then read the outcome. With record, keep the observation before each step."""
        plan = np.asarray(plan, dtype=np.float32)
        if plan.ndim != 2 or plan.shape[1] != 8:
            raise ValueError(f"plan: expected shape [T, 8], got {list(plan.shape)}")
        horizon = len(plan)
        images = {cam: np.empty((horizon, IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8) for cam in CAMERAS} if record else {}
        proprio = np.empty((horizon, 8), np.float32) if record else None
        tracker = self.task.tracker(self, phase)
        for t, action in enumerate(plan):
            if record:
                for cam in CAMERAS:
                    images[cam][t] = self.render(cam)
                proprio[t] = self.proprio()
            self.step(action)
            tracker.update(self)
        outcome = self.task.outcome(self, phase, tracker)
        return Segment(phase, plan, outcome, self.task.category(phase, outcome), images, proprio)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
