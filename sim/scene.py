"""MJCF for the parts every task shares: table, lights, front camera and the mocap-driven parallel
gripper with its wrist camera. Tasks add their objects as XML fragments (see sim/tasks)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

CONTROL_HZ = 15
SUBSTEPS = 32  # physics steps per control step: timestep = 1 / (15 * 32) ~ 2.1 ms
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)
IMAGE_SIZE = 64
CAMERAS = ("front", "wrist")
MAX_OPENING = 0.09  # finger separation (m) when fully open
HOME_POS = (-0.16, 0.0, 0.24)
FINGER_LENGTH = 0.095  # palm underside to fingertip

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class SceneVariation:
    """Appearance and size parameters, for out-of-distribution tests. Defaults are the training scene."""

    table_texture: str = "wood"  # wood | checker | flat
    table_rgb: RGB = (0.55, 0.40, 0.27)
    table_rgb2: RGB = (0.42, 0.30, 0.19)
    cup_rgb: RGB = (0.88, 0.88, 0.92)
    cup_scale: float = 1.0
    fork_rgb: RGB = (0.75, 0.77, 0.80)
    fork_scale: float = 1.0
    bowl_rgb: RGB = (0.20, 0.45, 0.75)
    bowl_scale: float = 1.0
    gripper_rgb: RGB = (0.15, 0.15, 0.17)

    TEXTURES = ("wood", "checker", "flat")

    def __post_init__(self):
        if self.table_texture not in self.TEXTURES:
            raise ValueError(f"table_texture: must be one of {list(self.TEXTURES)}, got {self.table_texture!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_rgb"):
                if len(value) != 3 or not all(0.0 <= float(c) <= 1.0 for c in value):
                    raise ValueError(f"{f.name}: needs 3 numbers in [0, 1], got {value!r}")
            if f.name.endswith("_scale") and not 0.7 <= float(value) <= 1.3:
                raise ValueError(f"{f.name}: must lie in [0.7, 1.3] (the gripper must still fit), got {value}")

    @classmethod
    def parse(cls, pairs: list[str] | None) -> SceneVariation:
        """Build from KEY=VALUE strings, e.g. ["cup_rgb=0.9,0.2,0.2", "table_texture=checker"]."""
        kwargs: dict = {}
        names = {f.name for f in dataclasses.fields(cls)}
        for pair in pairs or []:
            key, sep, raw = pair.partition("=")
            if not sep or key not in names:
                raise ValueError(f"scene variation {pair!r}: expected KEY=VALUE with KEY in {sorted(names)}")
            try:
                if key.endswith("_rgb"):
                    kwargs[key] = tuple(float(c) for c in raw.split(","))
                elif key.endswith("_scale"):
                    kwargs[key] = float(raw)
                else:
                    kwargs[key] = raw
            except ValueError:
                raise ValueError(f"scene variation {key}: cannot parse {raw!r}") from None
        return cls(**kwargs)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def rgb_str(rgb: RGB) -> str:
    return " ".join(f"{c:.3f}" for c in rgb)


def rgba(rgb: RGB, alpha: float = 1.0) -> str:
    return f"{rgb_str(rgb)} {alpha:.3f}"


def lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at pos looking at target (cameras look along their -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def yaw_quat(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation by yaw about world z; at yaw 0 the fingers point down and close along y."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_yaw(quat) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def box_ring(prefix: str, radius: float, thickness: float, half_height: float, z: float, n: int,
             extra: str) -> str:
    """A cylindrical wall approximated by n boxes (MuJoCo has no hollow cylinder primitive)."""
    half_width = radius * math.tan(math.pi / n) + 0.0005  # slight overlap, no gaps
    geoms = []
    for i in range(n):
        a = 2 * math.pi * i / n
        r = radius - thickness / 2
        geoms.append(
            f'<geom name="{prefix}{i}" type="box" size="{thickness / 2:.4f} {half_width:.4f} {half_height:.4f}" '
            f'pos="{r * math.cos(a):.4f} {r * math.sin(a):.4f} {z:.4f}" euler="0 0 {a:.5f}" {extra}/>'
        )
    return "\n".join(geoms)


def gripper_xml(variation: SceneVariation) -> str:
    """Mocap target welded to a free hand body (so contact forces act back on the hand), two fingers on
    slide joints with force-limited position actuators. The hand frame's origin is the tool centre point
    between the fingertips; at identity orientation the fingers point down and close along hand y."""
    c = rgba(variation.gripper_rgb)
    palm_z = FINGER_LENGTH - 0.012
    wrist_pos = (-0.09, 0.0, 0.09)
    return f"""
    <body name="mocap" mocap="true" pos="{HOME_POS[0]} {HOME_POS[1]} {HOME_POS[2]}"/>
    <body name="hand" pos="{HOME_POS[0]} {HOME_POS[1]} {HOME_POS[2]}" gravcomp="1">
      <freejoint name="hand"/>
      <inertial pos="0 0 {palm_z}" mass="0.6" diaginertia="0.002 0.002 0.002"/>
      <geom name="palm" type="box" size="0.014 0.056 0.012" pos="0 0 {palm_z + 0.012}" rgba="{c}"/>
      <geom name="wrist_link" type="cylinder" size="0.02 0.03" pos="0 0 {palm_z + 0.054}" rgba="{c}"/>
      <camera name="wrist" pos="{wrist_pos[0]} {wrist_pos[1]} {wrist_pos[2]}"
              xyaxes="{lookat_xyaxes(wrist_pos, (0.0, 0, -0.01))}" fovy="70"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {MAX_OPENING / 2}" damping="10"/>
        <geom name="finger_left" type="box" size="0.011 0.004 {FINGER_LENGTH / 2}" pos="0 0.004 {palm_z / 2 + 0.006}"
              mass="0.04" rgba="0.3 0.3 0.32 1" friction="2.0 0.05 0.002" condim="4"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {MAX_OPENING / 2}" damping="10"/>
        <geom name="finger_right" type="box" size="0.011 0.004 {FINGER_LENGTH / 2}" pos="0 -0.004 {palm_z / 2 + 0.006}"
              mass="0.04" rgba="0.3 0.3 0.32 1" friction="2.0 0.05 0.002" condim="4"/>
      </body>
    </body>"""


def table_assets(variation: SceneVariation) -> str:
    v = variation
    if v.table_texture == "flat":
        tex = f'<texture name="table" type="2d" builtin="flat" rgb1="{rgb_str(v.table_rgb)}" width="64" height="64"/>'
    elif v.table_texture == "checker":
        tex = (f'<texture name="table" type="2d" builtin="checker" rgb1="{rgb_str(v.table_rgb)}" '
               f'rgb2="{rgb_str(v.table_rgb2)}" width="64" height="64"/>')
    else:  # wood: fine random speckle over a base colour
        tex = (f'<texture name="table" type="2d" builtin="flat" rgb1="{rgb_str(v.table_rgb)}" '
               f'mark="random" random="0.25" markrgb="{rgb_str(v.table_rgb2)}" width="128" height="128"/>')
    return tex + '\n<material name="table" texture="table" texrepeat="4 4"/>'


def assemble(name: str, variation: SceneVariation, object_assets: str, object_bodies: str) -> str:
    """The full MJCF document of a task scene."""
    front_pos = (0.55, 0.0, 0.45)
    return f"""
<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP:.8f}" integrator="implicitfast" cone="elliptic" impratio="5" noslip_iterations="3"/>
  <visual>
    <global offwidth="{IMAGE_SIZE}" offheight="{IMAGE_SIZE}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.80 0.86" rgb2="0.35 0.38 0.42"
             width="32" height="32"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.30 0.30 0.32" rgb2="0.26 0.26 0.28"
             width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    {table_assets(variation)}
    {object_assets}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0.3 -0.3 1.5" dir="-0.2 0.2 -1" diffuse="0.55 0.55 0.55"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="floor"/>
    <geom name="table" type="box" size="0.45 0.4 0.02" pos="0.05 0 -0.02" material="table"/>
    <camera name="front" pos="{front_pos[0]} {front_pos[1]} {front_pos[2]}"
            xyaxes="{lookat_xyaxes(front_pos, (-0.04, 0, 0.09))}" fovy="50"/>
    {gripper_xml(variation)}
    {object_bodies}
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <equality>
    <weld name="hand_to_mocap" body1="mocap" body2="hand" solref="0.008 1"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="2000" forcerange="-15 15" ctrlrange="0 {MAX_OPENING / 2}"/>
    <position name="finger_right" joint="finger_right" kp="2000" forcerange="-15 15" ctrlrange="0 {MAX_OPENING / 2}"/>
  </actuator>
</mujoco>"""
