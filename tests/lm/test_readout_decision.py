"""A steer decision of a readout bundle is answered from what decides it (the class posterior and the
verdicts on the class narrations): no narration is decoded, the choice is the one that decoding every
narration gives, and a query that asks for decoding still gets every candidate's LM text."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.bundle import Bundle
from models.options import DEFAULT_OPTIONS
from models.steering import Query, _expected_fulfilment, _outcome_fulfilment, _posterior, readout_p_success, run_batch

CUP = Path(__file__).resolve().parents[2] / "bundles" / "cup"
TASK = "pick up the cup by its handle and keep it upright"


@pytest.fixture(scope="module")
def cup():
    return Bundle.load(CUP, device="cpu")


def request(bundle: Bundle, seed: int) -> dict:
    """Plans spread over the action range the bundle was trained on, at a grey observation."""
    wm, rng = bundle.world_model, np.random.default_rng(seed)
    low, high = (np.array(v, np.float32) for v in (wm.action_norm.low, wm.action_norm.high))
    plans = low + (high - low) * rng.uniform(0.1, 0.9, (24, bundle.manifest["action"]["horizon"], len(low)))
    obs = {"images": {c: np.full((wm.cfg.image_size, wm.cfg.image_size, 3), 128, np.uint8) for c in wm.cfg.cameras},
           "proprio": np.zeros(wm.cfg.proprio_dim, np.float32)}
    return {"observation": obs, "plans": plans.astype(np.float32)}


def decoder_forwards(bundle: Bundle):
    lm = bundle.narrator.lm
    causal = lm.model.get_base_model() if lm.has_adapters else lm.model
    calls: list[int] = []
    return calls, causal.get_decoder().register_forward_hook(lambda *a: calls.append(1))


def test_a_readout_decision_decodes_nothing_and_chooses_as_decoding_does(cup):
    outcomes = cup.narrator.outcome_narrations(DEFAULT_OPTIONS.narration_tokens)
    assert outcomes, "the Cup bundle's narrator has a readout"
    for seed in range(3):
        r = request(cup, seed)
        decoded = run_batch(cup, [Query("steer", TASK, r["observation"], r["plans"], k=6, decode=True)])[0]
        _outcome_fulfilment(cup.verifier, [(TASK, ())], outcomes, DEFAULT_OPTIONS.abstain_threshold)  # remembered
        calls, hook = decoder_forwards(cup)
        try:
            readout = run_batch(cup, [Query("steer", TASK, r["observation"], r["plans"], k=6)])[0]
        finally:
            hook.remove()
        assert calls == [], "a readout decision ran the LM"
        assert readout.chosen == decoded.chosen
        assert [c.members for c in readout.candidates] == [c.members for c in decoded.candidates]
        latents = torch.from_numpy(np.stack([c.latents for c in readout.candidates]))
        expected = readout_p_success(cup, TASK, latents)  # what the failure monitor reads
        likeliest = _posterior(cup, latents).argmax(-1).tolist()
        for c, cls, p in zip(readout.candidates, likeliest, expected.tolist(), strict=True):
            assert c.narration == outcomes[cls]
            assert c.p_success == pytest.approx(p, abs=1e-5)
            assert c.ok == (p >= DEFAULT_OPTIONS.abstain_threshold)
            assert (c.violated is None) == c.ok
        assert readout.abstain == (not any(c.ok for c in readout.candidates))


def test_a_decision_that_asks_for_narrations_decodes_them(cup):
    r = request(cup, 7)
    calls, hook = decoder_forwards(cup)
    try:
        decision = run_batch(cup, [Query("steer", TASK, r["observation"], r["plans"], k=6, decode=True)])[0]
    finally:
        hook.remove()
    assert calls, "the narrations were not decoded"
    assert all(c.narration.strip() for c in decision.candidates)


def test_only_the_classes_a_candidate_may_reach_are_judged_and_the_rest_moves_p_by_under_a_hundredth(cup):
    from models import steering

    outcomes = cup.narrator.outcome_narrations(DEFAULT_OPTIONS.narration_tokens)
    task = "Lift the mug, holding it by its ear."  # judged nowhere else in this module
    r = request(cup, 11)
    decision = run_batch(cup, [Query("steer", task, r["observation"], r["plans"], k=6)])[0]
    latents = torch.from_numpy(np.stack([c.latents for c in decision.candidates]))
    posterior = _posterior(cup, latents)
    memo = steering._FULFILMENT[cup.verifier][((task, ()), tuple(outcomes), DEFAULT_OPTIONS.abstain_threshold)]
    judged = set(torch.nonzero(~memo.p_success.isnan()).flatten().tolist())
    assert judged == steering._likely_classes(posterior)
    left_out = sorted(set(range(len(outcomes))) - judged)
    assert (posterior[:, left_out].sum(-1) < 1 - steering.COVERAGE + 1e-6).all()
    full = _outcome_fulfilment(cup.verifier, [(task, ())], outcomes, DEFAULT_OPTIONS.abstain_threshold)
    assert not full[(task, ())].p_success.isnan().any()  # asked for every class: the rest judged now
    exact = _expected_fulfilment(posterior, full[(task, ())].p_success)
    assert np.allclose([c.p_success for c in decision.candidates], exact, atol=1 - steering.COVERAGE)
