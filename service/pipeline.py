"""The models behind the service, for a batch of requests at once: aggregate each steer request's plans
into modes, imagine every candidate of every request in one world-model batch, narrate them all in one
LM batch, then choose (steer) and judge (steer, verify) with one batched LM call each."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from models.aggregate import aggregate_plans
from models.verifiers import MAX_OPTIONS
from models.world_model import downsample

from .schemas import NarrateRequest, Observation, ReturnFlags, SteerRequest, VerifyRequest
from .settings import Settings
from .spec import ModelSpec

JUDGE_CHUNK = MAX_OPTIONS  # the most narrations one judge item takes


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000


class Pipeline:
    def __init__(self, bundle, settings: Settings):
        self.bundle, self.settings = bundle, settings
        self.wm, self.narrator, self.verifier = bundle.world_model, bundle.narrator, bundle.verifier
        self.spec = ModelSpec.from_bundle(bundle)
        self.device = self.wm.device

    # ------------------------------------------------------------ stages
    def _imagine(self, observations: Sequence[Observation], plans: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Latent futures of each observation's plans, all in world-model batches of at most
        max_batch_candidates plans -> per observation [M_i, n_latents, D]."""
        images = {cam: torch.from_numpy(np.stack([o.images[cam] for o in observations])).to(self.device)
                  for cam in self.spec.cameras}
        proprio = torch.from_numpy(np.stack([o.proprio for o in observations])).to(self.device)
        counts = [len(p) for p in plans]
        all_plans = torch.from_numpy(np.concatenate(plans)).to(self.device)
        owner = torch.repeat_interleave(torch.arange(len(plans)), torch.tensor(counts))
        step = self.settings.max_batch_candidates
        out = []
        for s in range(0, len(all_plans), step):
            lat = self.wm.imagine_plans(images, proprio, all_plans[s:s + step], obs_index=owner[s:s + step])
            out.append(downsample(lat, self.spec.n_latents).float().cpu())
        return [x.numpy() for x in torch.cat(out).split(counts)]

    def _narrate(self, latents: np.ndarray) -> list[str]:
        step, out = self.settings.max_batch_candidates, []
        for s in range(0, len(latents), step):
            chunk = torch.from_numpy(latents[s:s + step]).to(self.device)
            out += self.narrator.narrate(chunk, max_new_tokens=self.settings.narration_tokens)
        return out

    def calibration(self, ks: Sequence[int]) -> str:
        """The choice calibration for a batch: the setting, else the bundle's (VerifierSpec.calibration_for)."""
        return self.bundle.verifier_spec.calibration_for(ks, self.settings.choice_calibration)

    def _judge(self, items: Sequence[tuple[str, list[str]]]) -> list[torch.Tensor]:
        """judge_many takes at most JUDGE_CHUNK narrations per item; longer verify requests are split
        into several items of one batched call and put back together."""
        parts, sizes = [], []
        for task, narrations in items:
            chunks = [narrations[s:s + JUDGE_CHUNK] for s in range(0, len(narrations), JUDGE_CHUNK)]
            parts += [(task, c) for c in chunks]
            sizes.append(len(chunks))
        flat = self.verifier.judge_many(parts) if parts else []
        out, offset = [], 0
        for size in sizes:
            out.append(torch.cat(flat[offset:offset + size]))
            offset += size
        return out

    # ------------------------------------------------------------ a batch
    @torch.inference_mode()
    def run(self, requests: Sequence[tuple[str, SteerRequest | NarrateRequest | VerifyRequest]]) -> list[dict]:
        """[(endpoint, validated request)] -> one result dict each, with "stage_ms" per stage."""
        n = len(requests)
        stage = [dict.fromkeys(("aggregate", "world_model", "narrate", "verify"), 0.0) for _ in range(n)]
        cands: list[np.ndarray | None] = [None] * n
        members: list[list[list[int]] | None] = [None] * n
        for i, (endpoint, req) in enumerate(requests):
            if endpoint == "steer":
                t0 = time.perf_counter()
                k = req.k or self.settings.default_k
                modes, labels = aggregate_plans(req.plans, k, seed=self.settings.aggregation_seed,
                                                representative=self.settings.plan_representative)
                cands[i], members[i] = modes, [np.flatnonzero(labels == c).tolist() for c in range(len(modes))]
                stage[i]["aggregate"] = _ms(t0)
            elif req.plans is not None:
                cands[i] = req.plans
        imagined = [i for i in range(n) if cands[i] is not None]

        latents: list[np.ndarray | None] = [None] * n
        narrations: list[list[str] | None] = [None] * n
        if imagined:
            t0 = time.perf_counter()
            for i, lat in zip(imagined, self._imagine([requests[i][1].observation for i in imagined],
                                                      [cands[i] for i in imagined]), strict=True):
                latents[i] = lat
            t_wm = _ms(t0)
            t0 = time.perf_counter()
            flat = self._narrate(np.concatenate([latents[i] for i in imagined]))
            t_narrate = _ms(t0)
            offset = 0
            for i in imagined:
                narrations[i], offset = flat[offset:offset + len(cands[i])], offset + len(cands[i])
                stage[i]["world_model"], stage[i]["narrate"] = t_wm, t_narrate
        for i, (endpoint, req) in enumerate(requests):
            if endpoint == "verify" and req.narrations is not None:
                narrations[i] = list(req.narrations)

        t0 = time.perf_counter()
        steer = [i for i in range(n) if requests[i][0] == "steer"]
        judged = [i for i in range(n) if requests[i][0] in ("steer", "verify")]
        items = [(requests[i][1].task, narrations[i]) for i in steer]
        calibrate = self.calibration([len(n) for _, n in items])
        scores = dict(zip(steer, self.verifier.choose_many(items, calibrate=calibrate), strict=True)) if steer else {}
        p_success = dict(zip(judged, self._judge([(requests[i][1].task, narrations[i]) for i in judged]),
                             strict=True)) if judged else {}
        t_verify = _ms(t0)
        for i in judged:
            stage[i]["verify"] = t_verify

        threshold = self.settings.abstain_threshold
        results = []
        for i, (endpoint, req) in enumerate(requests):
            if endpoint == "steer":
                res = self._steer_result(req.return_, cands[i], members[i], narrations[i], latents[i],
                                         scores[i].float().numpy(), p_success[i].float().numpy())
            elif endpoint == "narrate":
                res = {"narrations": narrations[i]}
                if req.return_.latents:
                    res["latents"] = list(latents[i])
            else:
                res = {"results": [{"ok": bool(p >= threshold), "p_success": float(p), "narration": t}
                                   for p, t in zip(p_success[i].float().tolist(), narrations[i], strict=True)],
                       "threshold": threshold}
            results.append({**res, "stage_ms": stage[i]})
        return results

    def _steer_result(self, flags: ReturnFlags, modes: np.ndarray, members: list[list[int]],
                      narrations: list[str], latents: np.ndarray, score: np.ndarray, p_success: np.ndarray) -> dict:
        threshold = self.settings.abstain_threshold
        candidates = []
        for c in range(len(modes)):
            cand = {"members": members[c], "narration": narrations[c], "score": float(score[c]),
                    "p_success": float(p_success[c]), "ok": bool(p_success[c] >= threshold)}
            if flags.plans:
                cand["plan"] = modes[c]
            if flags.latents:
                cand["latents"] = latents[c]
            candidates.append(cand)
        chosen = int(score.argmax())
        return {"chosen": chosen, "plan": modes[chosen], "candidates": candidates,
                "abstain": not any(c["ok"] for c in candidates), "threshold": threshold}

    # ------------------------------------------------------------ warm-up
    def synthetic_request(self, n_plans: int, seed: int = 0) -> SteerRequest:
        """A steer request of the right shapes: grey images, mid-range proprio, random plans spread over
        the action range the model was trained on. Used for the warm-up and by benchmarks."""
        rng = np.random.default_rng(seed)
        s = self.spec
        low, high = (np.array(v, dtype=np.float32) for v in (self.wm.action_norm.low, self.wm.action_norm.high))
        plans = low + (high - low) * rng.uniform(0.25, 0.75, size=(n_plans, s.horizon, s.action_dim))
        return SteerRequest(task="warm-up", plans=plans.astype(np.float32),
                            observation=Observation(
                                images={c: np.full((s.image_size, s.image_size, 3), 128, np.uint8)
                                        for c in s.cameras},
                                proprio=np.zeros(s.proprio_dim, np.float32)))

    def warm_up(self) -> None:
        """One steer and one text verify through every stage, so that lazy initialisation (kernels,
        tokenizer caches, allocator) happens before /readyz turns green."""
        req = self.synthetic_request(2 * self.settings.default_k)
        self.run([("steer", req)])
        self.run([("verify", VerifyRequest(task="warm-up", narrations=["the robot waits"]))])
