"""Scene: camera observations and proprio as the contract says, and scene variations (colours, sizes,
table texture) for out-of-distribution tests."""

from collections import Counter

import numpy as np
import pytest

from sim.env import TabletopEnv
from sim.scene import SceneVariation


def test_observation_has_both_cameras_and_the_measured_pose(cup_env):
    cup_env.reset(0)
    obs = cup_env.observe()
    assert set(obs["images"]) == {"front", "wrist"}
    for img in obs["images"].values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 5  # a real picture
    p = obs["proprio"]
    assert p.shape == (8,) and p.dtype == np.float32
    np.testing.assert_allclose(p[:3], (-0.16, 0.0, 0.24), atol=1e-3)
    np.testing.assert_allclose(p[3:7], (1, 0, 0, 0), atol=1e-3)
    assert p[7] == pytest.approx(0.04, abs=1e-3)


def test_commanded_pose_is_reached_in_free_space(cup_env):
    cup_env.reset(0)
    target = np.array([-0.1, 0.05, 0.2, np.cos(0.3), 0, 0, np.sin(0.3), 0.07], np.float32)
    for _ in range(15):
        cup_env.step(target)
    np.testing.assert_allclose(cup_env.proprio(), target, atol=2e-3)
    with pytest.raises(ValueError, match="action: expected 8 finite numbers"):
        cup_env.step(np.full(8, np.nan))


def front_view(*pairs):
    env = TabletopEnv("cup", SceneVariation.parse(list(pairs)))
    env.reset(2)
    return env.render("front").astype(float)


def test_scene_variation_changes_what_the_cameras_see():
    plain, red, checker = front_view(), front_view("cup_rgb=0.9,0.1,0.1"), front_view("table_texture=checker")
    # a red mug: the pixels that change are few (the mug) and turn red
    changed = np.abs(plain - red).sum(-1) > 60
    assert 20 < changed.sum() < 64 * 64 // 4
    assert (red[..., 0] - red[..., 1])[changed].mean() > (plain[..., 0] - plain[..., 1])[changed].mean() + 100
    # another table texture changes much of the picture
    assert (np.abs(plain - checker).sum(-1) > 30).sum() > 64 * 64 // 4


def test_a_larger_cup_is_still_grasped_by_its_handle(run_mode):
    env = TabletopEnv("cup", SceneVariation(cup_scale=1.2))
    cats = Counter(run_mode(env, seed, ["handle"])[0].category for seed in range(6))
    assert cats["handle_lift"] >= 5, cats


@pytest.mark.parametrize("pairs, message", [
    (["cup_rgb=1,2,3"], "cup_rgb: needs 3 numbers in"),
    (["cup_scale=2"], r"cup_scale: must lie in \[0.7, 1.3\]"),
    (["table_texture=marble"], "table_texture: must be one of"),
    (["colour=red"], "expected KEY=VALUE with KEY in"),
    (["bowl_scale=big"], "bowl_scale: cannot parse 'big'"),
])
def test_bad_scene_variations_are_refused(pairs, message):
    with pytest.raises(ValueError, match=message):
        SceneVariation.parse(pairs)
