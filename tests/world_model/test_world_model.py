import json

import numpy as np
import pytest
import torch

from models.normalize import MinMax
from models.world_model import WorldModel, WorldModelConfig, downsample

CAMS = ("front", "wrist")


def make_model(seed: int = 0, **overrides) -> WorldModel:
    torch.manual_seed(seed)
    cfg = WorldModelConfig.preset("tiny", image_size=32, **overrides)
    low = np.linspace(-1, 0, 8)
    norm = MinMax(low.tolist(), (low + 2).tolist())
    return WorldModel(cfg, norm, norm).eval()


def observation(batch: int, seed: int = 0, length: int | None = None):
    g = torch.Generator().manual_seed(seed)
    lead = (batch,) if length is None else (batch, length)
    images = {c: torch.randint(0, 256, (*lead, 32, 32, 3), generator=g, dtype=torch.uint8) for c in CAMS}
    return images, torch.randn(*lead, 8, generator=g)


@pytest.mark.parametrize("discrete", [0, 32])
def test_imagine_plans_gives_one_latent_per_plan_step_of_stoch_plus_deter(discrete):
    model = make_model(discrete=discrete)
    images, proprio = observation(1)
    latents = model.imagine_plans(images, proprio, torch.randn(6, 64, 8))
    cfg = model.cfg
    assert latents.shape == (6, 64, cfg.stoch * (discrete or 1) + cfg.deter)
    assert model.latent_dim == latents.shape[-1]
    assert torch.isfinite(latents).all()
    # every plan starts from the same posterior of the one observation
    assert torch.equal(latents[:, 0], latents[:1, 0].expand(6, -1))


def test_different_plans_imagine_different_futures():
    model = make_model()
    images, proprio = observation(1)
    plans = torch.randn(2, 16, 8)
    latents = model.imagine_plans(images, proprio, plans)
    assert not torch.allclose(latents[0, 1:], latents[1, 1:])


def test_discrete_state_is_one_hot_per_variable():
    model = make_model(discrete=16)
    images, proprio = observation(1)
    stoch = model.imagine_plans(images, proprio, torch.randn(3, 8, 8))[..., : model.cfg.stoch_flat]
    per_var = stoch.view(3, 8, model.cfg.stoch, 16)
    assert torch.equal(per_var.sum(-1), torch.ones(3, 8, model.cfg.stoch))


def test_is_first_resets_the_carried_state():
    model = make_model()
    images, proprio = observation(1, length=10)
    embed = model.embed(images, proprio)
    actions = torch.randn(1, 10, 8)
    is_first = torch.zeros(1, 10, dtype=torch.bool)
    is_first[:, 0] = True
    carried, _ = model.rssm.observe(embed, actions, is_first, sample=False)
    is_first[:, 6] = True
    reset, _ = model.rssm.observe(embed, actions, is_first, sample=False)
    fresh, _ = model.rssm.observe(embed[:, 6:], actions[:, 6:], is_first[:, 6:], sample=False)
    assert torch.allclose(reset[6].feature(), fresh[0].feature(), atol=1e-6)
    assert torch.allclose(reset[9].feature(), fresh[3].feature(), atol=1e-6)
    assert not torch.allclose(carried[6].feature(), reset[6].feature())


def test_rolling_out_plans_together_equals_one_at_a_time():
    model = make_model()
    images, proprio = observation(3, seed=1)
    plans = torch.randn(7, 20, 8)
    obs_index = torch.tensor([0, 0, 1, 2, 2, 2, 1])
    together = model.imagine_plans(images, proprio, plans, obs_index=obs_index)
    for m in range(7):
        b = int(obs_index[m])
        alone = model.imagine_plans({c: v[b:b + 1] for c, v in images.items()}, proprio[b:b + 1], plans[m:m + 1])
        assert torch.allclose(together[m], alone[0], atol=1e-5), m


def test_history_of_observations_changes_the_current_state():
    model = make_model()
    images, proprio = observation(1, length=4)
    plans = torch.randn(2, 8, 8)
    with_history = model.imagine_plans(images, proprio, plans, history_actions=torch.randn(1, 3, 8))
    current_only = model.imagine_plans({c: v[:, -1] for c, v in images.items()}, proprio[:, -1], plans)
    assert with_history.shape == current_only.shape
    assert not torch.allclose(with_history, current_only)
    with pytest.raises(ValueError, match="history_actions must be"):
        model.imagine_plans(images, proprio, plans, history_actions=torch.randn(1, 2, 8))


def test_missing_camera_is_named():
    model = make_model()
    images, proprio = observation(1)
    with pytest.raises(KeyError, match="wrist"):
        model.imagine_plans({"front": images["front"]}, proprio, torch.randn(1, 4, 8))


def test_downsample_keeps_first_and_last_of_evenly_spaced_states():
    latents = torch.arange(64.0).view(1, 64, 1).expand(2, 64, 3)
    picked = downsample(latents, 16)
    assert picked.shape == (2, 16, 3)
    steps = picked[0, :, 0]
    assert steps[0] == 0 and steps[-1] == 63
    gaps = steps.diff()
    assert gaps.min() >= 4 and gaps.max() <= 5
    short = downsample(latents[:, :10], 16)[0, :, 0]  # a 10-step chunk: every state, some twice, in order
    assert short[0] == 0 and short[-1] == 9 and set(short.tolist()) == set(range(10)) and (short.diff() >= 0).all()


def test_decode_gives_uint8_images_per_camera():
    model = make_model()
    images, proprio = observation(1)
    latents = model.imagine_plans(images, proprio, torch.randn(2, 5, 8))
    decoded = model.decode(latents)
    assert set(decoded) == set(CAMS)
    assert decoded["front"].shape == (2, 5, 32, 32, 3) and decoded["front"].dtype == torch.uint8


def test_posterior_latents_follow_the_real_sequence():
    model = make_model()
    images, proprio = observation(2, length=6)
    latents = model.posterior_latents(images, proprio, torch.randn(2, 6, 8))
    assert latents.shape == (2, 6, model.latent_dim)
    first = model.imagine_plans({c: v[:, 0] for c, v in images.items()}, proprio[:, 0], torch.randn(2, 3, 8))
    assert torch.allclose(latents[:, 0], first[:, 0], atol=1e-5)


def test_normalisation_round_trip_and_range():
    values = np.random.default_rng(0).normal(size=(500, 8)) * np.arange(1, 9)
    values[:, 3] = 0.7  # a dimension that never moves
    norm = MinMax.fit(values)
    x = torch.tensor(values, dtype=torch.float32)
    scaled = norm.normalize(x)
    moving = [i for i in range(8) if i != 3]
    assert torch.allclose(scaled[:, moving].min(0).values, torch.full((7,), -1.0), atol=1e-5)
    assert torch.allclose(scaled[:, moving].max(0).values, torch.full((7,), 1.0), atol=1e-5)
    assert torch.allclose(scaled[:, 3], torch.zeros(500))
    assert torch.allclose(norm.denormalize(scaled), x, atol=1e-4)
    again = MinMax.from_json(json.loads(json.dumps(norm.to_json())), 8, "proprio")
    assert torch.equal(again.normalize(x), scaled)
    with pytest.raises(ValueError, match="proprio"):
        MinMax.from_json({"low": [0.0] * 7, "high": [1.0] * 7}, 8, "proprio")


def test_save_then_load_gives_identical_latents_and_stats(tmp_path):
    model = make_model(seed=3)
    images, proprio = observation(1)
    plans = torch.randn(4, 12, 8)
    before = model.imagine_plans(images, proprio, plans)
    model.save(tmp_path)
    meta = json.loads((tmp_path / "world_model.json").read_text())
    assert meta["normalization"]["action"] == model.action_norm.to_json()
    loaded = WorldModel.load(tmp_path)
    assert torch.equal(loaded.imagine_plans(images, proprio, plans), before)


def test_load_refuses_weights_that_do_not_match_the_config(tmp_path):
    make_model().save(tmp_path)
    meta = json.loads((tmp_path / "world_model.json").read_text())
    meta["config"]["deter"] = 48
    (tmp_path / "world_model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="shape"):
        WorldModel.load(tmp_path)
    meta["config"]["deter"] = 32
    meta["config"]["colour"] = "red"
    (tmp_path / "world_model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown keys"):
        WorldModel.load(tmp_path)
    (tmp_path / "world_model.safetensors").unlink()
    with pytest.raises(FileNotFoundError):
        WorldModel.load(tmp_path)


def test_presets_match_the_papers_released_config():
    paper = WorldModelConfig.preset("paper")
    assert (paper.deter, paper.stoch, paper.hidden, paper.cnn_depth) == (512, 32, 512, 32)
    assert (paper.mlp_layers, paper.mlp_units, paper.discrete) == (5, 1024, 0)
    model = WorldModel(paper)
    assert [m.out_channels for m in model.image_encoder.net if isinstance(m, torch.nn.Conv2d)] == [32, 64, 128, 256]
    with pytest.raises(ValueError, match="unknown world-model preset"):
        WorldModelConfig.preset("huge")
