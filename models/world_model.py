"""DreamerV3-style world model (RSSM) as FOREWARN uses it: encode the current observation, imagine the
latent future of many candidate plans at once, decode latents back to images for inspection."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from .networks import (
    ConvDecoder,
    ConvEncoder,
    LayerNormGRUCell,
    images_to_input,
    kl_free_bits,
    mlp,
    symlog,
)
from .normalize import MinMax

FORMAT_VERSION = 1
WEIGHTS_FILE = "world_model.safetensors"
CONFIG_FILE = "world_model.json"


# FOREWARN's released config is `paper` (the dataclass defaults); `small` trains on a 2-core CPU within
# a session; `tiny` is for tests.
PRESETS: dict[str, dict] = {
    "paper": {},
    "small": dict(cnn_depth=16, mlp_units=256, mlp_layers=2, deter=256, hidden=256, stoch=32),
    "tiny": dict(cnn_depth=4, mlp_units=32, mlp_layers=1, deter=32, hidden=32, stoch=8),
}


@dataclass(frozen=True)
class WorldModelConfig:
    cameras: tuple[str, ...] = ("front", "wrist")
    image_size: int = 64
    proprio_dim: int = 8
    action_dim: int = 8
    cnn_depth: int = 32
    mlp_units: int = 1024
    mlp_layers: int = 5
    deter: int = 512
    hidden: int = 512
    stoch: int = 32  # continuous: Gaussian dims; discrete: number of categorical variables
    discrete: int = 0  # classes per categorical variable; 0 = continuous Gaussian state
    unimix: float = 0.01
    min_std: float = 0.1
    free_bits: float = 1.0
    dyn_scale: float = 0.5
    rep_scale: float = 0.1

    @classmethod
    def preset(cls, name: str, **overrides) -> WorldModelConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown world-model preset {name!r}; choose from {sorted(PRESETS)}")
        overrides = {k: tuple(v) if k == "cameras" else v for k, v in overrides.items()}
        return cls(**{**PRESETS[name], **overrides})

    @property
    def stoch_flat(self) -> int:
        return self.stoch * (self.discrete or 1)

    @property
    def latent_dim(self) -> int:
        return self.stoch_flat + self.deter

    def to_json(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        return d

    @classmethod
    def from_json(cls, d: dict) -> WorldModelConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"world-model config has unknown keys {sorted(unknown)}")
        return cls(**{**d, "cameras": tuple(d.get("cameras", cls.cameras))})


@dataclass
class State:
    """RSSM state: deterministic GRU state plus the stochastic sample and its distribution's stats."""

    deter: torch.Tensor
    stoch: torch.Tensor  # flat [B, stoch_flat]
    stats: dict[str, torch.Tensor] = field(default_factory=dict)

    def feature(self) -> torch.Tensor:
        return torch.cat([self.stoch, self.deter], -1)

    def index(self, idx: torch.Tensor) -> State:
        return State(self.deter[idx], self.stoch[idx], {k: v[idx] for k, v in self.stats.items()})


class RSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig, embed_dim: int):
        super().__init__()
        self.cfg = cfg
        stats_dim = cfg.stoch * cfg.discrete if cfg.discrete else 2 * cfg.stoch
        self.img_in = mlp(cfg.stoch_flat + cfg.action_dim, cfg.hidden, 1)
        self.gru = LayerNormGRUCell(cfg.hidden, cfg.deter)
        self.prior_head = mlp(cfg.deter, cfg.hidden, 1, stats_dim)
        self.post_head = mlp(cfg.deter + embed_dim, cfg.hidden, 1, stats_dim)

    def initial(self, batch: int, device: torch.device, dtype: torch.dtype = torch.float32) -> State:
        z = torch.zeros(batch, self.cfg.stoch_flat, device=device, dtype=dtype)
        return State(torch.zeros(batch, self.cfg.deter, device=device, dtype=dtype), z, {})

    def _stats(self, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        if cfg.discrete:
            logits = raw.view(*raw.shape[:-1], cfg.stoch, cfg.discrete).float()
            probs = (1 - cfg.unimix) * logits.softmax(-1) + cfg.unimix / cfg.discrete
            return {"logits": probs.log()}
        mean, std = raw.float().chunk(2, -1)
        return {"mean": mean, "std": 2 * torch.sigmoid(std / 2) + cfg.min_std}

    def dist(self, stats: dict[str, torch.Tensor]) -> torch.distributions.Distribution:
        if self.cfg.discrete:
            return torch.distributions.Independent(
                torch.distributions.OneHotCategoricalStraightThrough(logits=stats["logits"]), 1)
        return torch.distributions.Independent(torch.distributions.Normal(stats["mean"], stats["std"]), 1)

    def _stoch(self, stats: dict[str, torch.Tensor], sample: bool) -> torch.Tensor:
        if self.cfg.discrete:
            if sample:
                z = self.dist(stats).rsample()
            else:
                z = F.one_hot(stats["logits"].argmax(-1), self.cfg.discrete).float()
            return z.flatten(-2)
        return self.dist(stats).rsample() if sample else stats["mean"]

    def img_step(self, prev: State, action: torch.Tensor, sample: bool = True) -> State:
        x = self.img_in(torch.cat([prev.stoch, action], -1))
        deter = self.gru(x, prev.deter)
        stats = self._stats(self.prior_head(deter))
        return State(deter, self._stoch(stats, sample).to(deter.dtype), stats)

    def obs_step(self, prev: State, prev_action: torch.Tensor, embed: torch.Tensor, is_first: torch.Tensor,
                 sample: bool = True) -> tuple[State, State]:
        # an episode start wipes the carried state and the action that "led" to it
        keep = (~is_first).to(prev.deter.dtype)[:, None]
        prev = State(prev.deter * keep, prev.stoch * keep, {})
        prior = self.img_step(prev, prev_action * keep, sample)
        stats = self._stats(self.post_head(torch.cat([prior.deter, embed], -1)))
        post = State(prior.deter, self._stoch(stats, sample).to(prior.deter.dtype), stats)
        return post, prior

    def observe(self, embed: torch.Tensor, prev_actions: torch.Tensor, is_first: torch.Tensor,
                state: State | None = None, sample: bool = True) -> tuple[list[State], list[State]]:
        """Posterior and prior states along [B, L] sequences; prev_actions[:, t] led to step t."""
        state = state or self.initial(embed.shape[0], embed.device, embed.dtype)
        posts, priors = [], []
        for t in range(embed.shape[1]):
            state, prior = self.obs_step(state, prev_actions[:, t], embed[:, t], is_first[:, t], sample)
            posts.append(state)
            priors.append(prior)
        return posts, priors

    def imagine(self, state: State, actions: torch.Tensor, sample: bool = False) -> list[State]:
        """Prior rollout from `state` under actions [B, L, A]; returns the L states after each action."""
        out = []
        for t in range(actions.shape[1]):
            state = self.img_step(state, actions[:, t], sample)
            out.append(state)
        return out


def stack_feature(states: list[State]) -> torch.Tensor:
    return torch.stack([s.feature() for s in states], 1)


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig, proprio_norm: MinMax | None = None,
                 action_norm: MinMax | None = None):
        super().__init__()
        self.cfg = cfg
        self.proprio_norm = proprio_norm or MinMax.identity(cfg.proprio_dim)
        self.action_norm = action_norm or MinMax.identity(cfg.action_dim)
        channels = 3 * len(cfg.cameras)
        self.image_encoder = ConvEncoder(channels, cfg.cnn_depth, image_size=cfg.image_size)
        self.proprio_encoder = mlp(cfg.proprio_dim, cfg.mlp_units, cfg.mlp_layers)
        embed_dim = self.image_encoder.out_dim + (cfg.mlp_units if cfg.mlp_layers else cfg.proprio_dim)
        self.rssm = RSSM(cfg, embed_dim)
        self.image_decoder = ConvDecoder(cfg.latent_dim, channels, cfg.cnn_depth, image_size=cfg.image_size)
        self.proprio_decoder = mlp(cfg.latent_dim, cfg.mlp_units, cfg.mlp_layers, cfg.proprio_dim)

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ---- inputs ----------------------------------------------------------------------------------
    def stack_cameras(self, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """{camera: uint8 [..., H, W, 3]} -> float [..., 3*cams, H, W], channel-stacked in config order."""
        missing = [c for c in self.cfg.cameras if c not in images]
        if missing:
            raise KeyError(f"missing camera(s) {missing}; the model expects {list(self.cfg.cameras)}")
        return torch.cat([images_to_input(images[c].to(self.device)) for c in self.cfg.cameras], -3)

    def embed(self, images: dict[str, torch.Tensor], proprio: torch.Tensor) -> torch.Tensor:
        """Encode [..., ] observations; proprio in robot units (normalised, then symlog, here)."""
        x = self.stack_cameras(images)
        lead = x.shape[:-3]
        img = self.image_encoder(x.reshape(-1, *x.shape[-3:])).view(*lead, -1)
        prop = self.proprio_encoder(symlog(self.proprio_norm.normalize(proprio.to(self.device).float())))
        return torch.cat([img, prop], -1)

    def _prev_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """actions[:, t] is taken at obs t; the RSSM step into obs t needs actions[:, t-1] (zero at t=0)."""
        a = self.action_norm.normalize(actions.to(self.device).float())
        return torch.cat([torch.zeros_like(a[:, :1]), a[:, :-1]], 1)

    # ---- training --------------------------------------------------------------------------------
    def loss(self, images: dict[str, torch.Tensor], proprio: torch.Tensor, actions: torch.Tensor,
             is_first: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """DreamerV3 world-model loss over [B, L] windows: reconstruction + balanced KL with free bits."""
        cfg = self.cfg
        embed = self.embed(images, proprio)
        posts, priors = self.rssm.observe(embed, self._prev_actions(actions), is_first.to(self.device))
        feat = stack_feature(posts)
        post_stats = {k: torch.stack([s.stats[k] for s in posts], 1) for k in posts[0].stats}
        prior_stats = {k: torch.stack([s.stats[k] for s in priors], 1) for k in priors[0].stats}
        sg = {k: v.detach() for k, v in post_stats.items()}
        sg_prior = {k: v.detach() for k, v in prior_stats.items()}
        dyn = kl_free_bits(self.rssm.dist(sg), self.rssm.dist(prior_stats), cfg.free_bits).mean()
        rep = kl_free_bits(self.rssm.dist(post_stats), self.rssm.dist(sg_prior), cfg.free_bits).mean()
        target = self.stack_cameras(images)
        recon = self.image_decoder(feat.flatten(0, 1)).view_as(target)
        image_loss = (recon - target).square().sum((-3, -2, -1)).mean()
        prop_target = symlog(self.proprio_norm.normalize(proprio.to(self.device).float()))
        proprio_loss = (self.proprio_decoder(feat) - prop_target).square().sum(-1).mean()
        total = image_loss + proprio_loss + cfg.dyn_scale * dyn + cfg.rep_scale * rep
        terms = {"image": image_loss.item(), "proprio": proprio_loss.item(), "dyn": dyn.item(), "rep": rep.item()}
        return total, terms

    # ---- serving ---------------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, images: dict[str, torch.Tensor], proprio: torch.Tensor,
               history_actions: torch.Tensor | None = None) -> State:
        """Posterior (mean) state at the last of [B, L] observations, or of [B] single observations.
        history_actions [B, L-1, A] are the actions taken between the L observations."""
        single = proprio.dim() == 2
        if single:
            images = {c: v.unsqueeze(1) for c, v in images.items()}
            proprio = proprio.unsqueeze(1)
        b, length = proprio.shape[:2]
        a_dim = self.cfg.action_dim
        hist = history_actions if history_actions is not None else torch.zeros(b, length - 1, a_dim)
        if hist.shape != (b, length - 1, a_dim):
            raise ValueError(f"history_actions must be [{b}, {length - 1}, {a_dim}], got {list(hist.shape)}")
        # pad one dummy action at the end: _prev_actions shifts right, so it is never used
        actions = torch.cat([hist.to(self.device).float(), torch.zeros(b, 1, a_dim, device=self.device)], 1)
        is_first = torch.zeros(b, length, dtype=torch.bool, device=self.device)
        is_first[:, 0] = True
        with self._autocast():
            posts, _ = self.rssm.observe(self.embed(images, proprio), self._prev_actions(actions), is_first,
                                         sample=False)
        return posts[-1]

    @torch.no_grad()
    def imagine_plans(self, images: dict[str, torch.Tensor], proprio: torch.Tensor, plans: torch.Tensor,
                      obs_index: torch.Tensor | None = None,
                      history_actions: torch.Tensor | None = None) -> torch.Tensor:
        """Latent futures [M, T, D] of M plans [M, T, A]: state 0 is the posterior of the plan's current
        observation, state t+1 the prior mean after action t. All plans roll out in one batch."""
        start = self.encode(images, proprio, history_actions)
        b, m = start.deter.shape[0], plans.shape[0]
        if obs_index is None:
            if b not in (1, m):
                raise ValueError(f"{b} observations for {m} plans: pass obs_index")
            obs_index = torch.zeros(m, dtype=torch.long) if b == 1 else torch.arange(m)
        start = start.index(obs_index.to(self.device))
        actions = self.action_norm.normalize(plans.to(self.device).float())
        with self._autocast():
            future = self.rssm.imagine(start, actions[:, :-1], sample=False)
        return stack_feature([start, *future]).float()

    @torch.no_grad()
    def posterior_latents(self, images: dict[str, torch.Tensor], proprio: torch.Tensor,
                          actions: torch.Tensor) -> torch.Tensor:
        """Posterior mean latents [B, T, D] along a real [B, T] sequence (FOREWARN-Oracle)."""
        is_first = torch.zeros(proprio.shape[:2], dtype=torch.bool, device=self.device)
        is_first[:, 0] = True
        with self._autocast():
            posts, _ = self.rssm.observe(self.embed(images, proprio), self._prev_actions(actions), is_first,
                                         sample=False)
        return stack_feature(posts).float()

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> dict[str, torch.Tensor]:
        """Latents [..., D] -> {camera: uint8 [..., H, W, 3]}, to look at imagined rollouts."""
        lead = latents.shape[:-1]
        x = self.image_decoder(latents.reshape(-1, latents.shape[-1]).to(self.device).float())
        x = ((x + 0.5).clamp(0, 1) * 255).round().to(torch.uint8)
        x = x.view(*lead, *x.shape[1:]).movedim(-3, -1)  # [..., H, W, 3*cams]
        return {c: x[..., 3 * i:3 * i + 3] for i, c in enumerate(self.cfg.cameras)}

    def _autocast(self):
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.device.type == "cuda")

    # ---- files -----------------------------------------------------------------------------------
    def manifest(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "config": self.cfg.to_json(),
            "latent_dim": self.latent_dim,
            "normalization": {"proprio": self.proprio_norm.to_json(), "action": self.action_norm.to_json()},
        }

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().float().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, directory / WEIGHTS_FILE, metadata={"format": "forewarn-world-model"})
        (directory / CONFIG_FILE).write_text(json.dumps(self.manifest(), indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device | None = None) -> WorldModel:
        directory = Path(directory)
        return cls.from_files(directory / WEIGHTS_FILE, directory / CONFIG_FILE, device)

    @classmethod
    def from_files(cls, weights: str | Path, config: str | Path,
                   device: str | torch.device | None = None) -> WorldModel:
        for p in (weights, config):
            if not Path(p).is_file():
                raise FileNotFoundError(f"world model file missing: {p}")
        meta = json.loads(Path(config).read_text())
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{config}: format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
        cfg = WorldModelConfig.from_json(meta["config"])
        norm = meta.get("normalization", {})
        model = cls(cfg, MinMax.from_json(norm.get("proprio", {}), cfg.proprio_dim, "proprio"),
                    MinMax.from_json(norm.get("action", {}), cfg.action_dim, "action"))
        state = load_file(str(weights))
        expected = model.state_dict()
        missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ValueError(f"{weights} does not match its config: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")
        bad = [k for k in expected if expected[k].shape != state[k].shape]
        if bad:
            k = bad[0]
            raise ValueError(f"{weights}: tensor {k} has shape {list(state[k].shape)}, "
                             f"config implies {list(expected[k].shape)}")
        model.load_state_dict(state)
        return model.to(device or "cpu").eval()


def downsample(latents: torch.Tensor, n: int = 16) -> torch.Tensor:
    """[..., T, D] -> [..., n, D]: n evenly spaced states, the first and the last included. A plan
    shorter than n (openpi's 10-step chunks) repeats states, in order."""
    t = latents.shape[-2]
    idx = torch.linspace(0, t - 1, n, device=latents.device).round().long()
    return latents.index_select(-2, idx)
