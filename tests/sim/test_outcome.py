"""The outcome reader labels known states and executed behaviours correctly; narrations vary in wording
but not in meaning."""

import math

import numpy as np

from sim.scene import yaw_quat


def hold_plan(env):
    """Keep the gripper where it is for 64 steps."""
    return np.tile(env.proprio(), (64, 1))


def set_free_body(env, joint, pos, quat):
    adr = env.model.jnt_qposadr[env.model.joint(joint).id]
    env.data.qpos[adr:adr + 3] = pos
    env.data.qpos[adr + 3:adr + 7] = quat
    env.data.qvel[env.model.jnt_dofadr[env.model.joint(joint).id]:][:6] = 0


def test_untouched_upright_cup_reads_as_not_grasped(cup_env):
    cup_env.reset(0)
    seg = cup_env.execute(hold_plan(cup_env), "grasp")
    o = seg.outcome
    assert (o["grasped_part"], o["lifted"], o["tipped"], o["finger_inside"], o["dropped"]) == (
        "none", False, False, False, False)
    assert o["tilt_deg"] < 2 and o["displacement"] < 0.005 and o["lifted_height"] < 0.005
    assert seg.category == "grasp_failed"


def test_cup_lying_on_its_side_reads_as_knocked_over(cup_env):
    cup_env.reset(1)
    side = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])  # 90 degrees about x
    set_free_body(cup_env, "cup", (0.03, 0.0, cup_env.task.geom.radius + 0.002), side)
    seg = cup_env.execute(hold_plan(cup_env), "grasp")
    assert seg.outcome["tipped"] and seg.outcome["tilt_deg"] > 80
    assert not seg.outcome["lifted"]
    assert seg.category == "knocked_over"
    texts = {cup_env.task.narrate("grasp", seg.outcome, np.random.default_rng(s)) for s in range(20)}
    assert all(" over" in t or " down" in t for t in texts) and not any("lifts" in t for t in texts), texts


def test_handle_and_rim_grasps_read_part_lift_and_finger_inside(cup_env, run_mode):
    handle = run_mode(cup_env, 3, ["handle"])[0].outcome
    assert handle["grasped_part"] == "handle" and handle["lifted"] and not handle["finger_inside"]
    assert handle["lifted_height"] > 0.05 and not handle["tipped"]
    rim = run_mode(cup_env, 3, ["rim"])[0].outcome
    assert rim["grasped_part"] == "rim" and rim["lifted"] and rim["finger_inside"]


def test_narrations_have_several_phrasings_with_the_same_facts(cup_env, run_mode):
    seg = run_mode(cup_env, 3, ["handle"])[0]
    texts = {cup_env.task.narrate("grasp", seg.outcome, np.random.default_rng(s)) for s in range(20)}
    assert len(texts) >= 2
    height = f"{round(seg.outcome['lifted_height'] * 100)} cm"
    assert all("handle" in t and height in t and "inside the cup" not in t for t in texts), texts
    canonical = cup_env.task.narrate("grasp", seg.outcome, None)
    assert canonical in texts and canonical == cup_env.task.narrate("grasp", seg.outcome, None)


def test_fork_resting_place_reads_bowl_or_table(fork_env):
    fork_env.reset(0)
    bowl = fork_env.data.xpos[fork_env.model.body("bowl").id]
    set_free_body(fork_env, "fork", (bowl[0], bowl[1], 0.012), yaw_quat(0.3))
    seg = fork_env.execute(hold_plan(fork_env), "place")
    assert seg.outcome["fork_location"] == "in_bowl"
    assert not seg.outcome["held_at_place"] and seg.category == "nothing_to_place"
    assert seg.outcome["grasped_part"] is None  # no pick ran: pick fields unknown, not invented
    fork_env.reset(0)
    seg = fork_env.execute(hold_plan(fork_env), "place")
    assert seg.outcome["fork_location"] == "on_table"


def test_fork_pick_reads_part_and_tine_contact(fork_env, run_mode):
    by_handle = run_mode(fork_env, 2, ["handle", "low"])
    assert by_handle[0].outcome["grasped_part"] == "handle" and not by_handle[0].outcome["touched_tines"]
    assert by_handle[1].outcome["grasped_part"] == "handle"  # the place outcome carries the pick's fields
    assert by_handle[1].outcome["fork_location"] == "in_bowl" and not by_handle[1].outcome["released_high"]
    by_tines = run_mode(fork_env, 2, ["tines", "high"])
    assert by_tines[0].outcome["grasped_part"] == "tines" and by_tines[0].outcome["touched_tines"]
    assert by_tines[1].outcome["released_high"] and by_tines[1].outcome["release_height"] > 0.10
    assert by_handle[1].outcome["release_height"] < 0.10
