"""Steering weighs the outcomes a readout narrator foresees (models.steering): each outcome class is
narrated once from the class alone and judged once per task, and a mode's choice score is its expected
fulfilment of the task over its class posterior. A decision that decodes every narration chooses the
same; one answered from the readout also narrates and judges by it. The shipped Cup bundle, in the
simulator."""

from pathlib import Path

import numpy as np
import pytest
import torch

from models.options import SteerOptions
from models.steering import Query, run_batch, steer
from models.verifiers import choice_from_judgement
from sim.policy import BasePolicy
from sim.spec import load_spec
from training.narration_categories import narration_category

CUP = Path(__file__).resolve().parents[2] / "bundles" / "cup"


@pytest.fixture(scope="module")
def cup_bundle():
    from models.bundle import Bundle

    return Bundle.load(CUP, device="cpu")


def test_the_shipped_cup_narrator_names_each_outcome_class_from_the_class_alone(cup_bundle):
    narrations = cup_bundle.narrator.outcome_narrations()
    assert len(narrations) == cup_bundle.lm.projector.n_classes >= 3
    named = [narration_category("cup", "grasp", n) for n in narrations]
    assert {"handle_lift", "rim_lift", "knocked_over"} <= set(named), narrations
    assert len(set(named)) == len(named), narrations  # one outcome per class, none named twice


def test_the_choice_is_the_expected_fulfilment_over_the_readouts_outcomes(cup_bundle, cup_env):
    cup_env.reset(11)
    plans, _ = BasePolicy(cup_env.task).sample(cup_env, "grasp", 40, np.random.default_rng(3))
    task = load_spec("cup_serve").description
    weighed = steer(cup_bundle, cup_env.observe(), plans, task, k=6)  # answered from the readout
    decoded = run_batch(cup_bundle, [Query("steer", task, cup_env.observe(), plans.astype(np.float32), k=6,
                                           decode=True)])[0]
    plain = steer(cup_bundle, cup_env.observe(), plans, task, k=6, options=SteerOptions(weigh_outcomes=False))

    # decoded, the narrations and their own judgements are those without weighing: only the score changes
    assert [c.narration for c in decoded.candidates] == [c.narration for c in plain.candidates]
    np.testing.assert_allclose([c.p_success for c in decoded.candidates], [c.p_success for c in plain.candidates],
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([c.score for c in plain.candidates],
                               choice_from_judgement(torch.tensor([c.p_success for c in plain.candidates])),
                               rtol=1e-4, atol=1e-6)

    outcomes = cup_bundle.narrator.outcome_narrations()
    fulfils = cup_bundle.verifier.check_many([(task, outcomes)], 0.5)[0].p_success.float()
    handle = next(i for i, n in enumerate(outcomes) if narration_category("cup", "grasp", n) == "handle_lift")
    assert fulfils[handle] == fulfils.max() and fulfils[handle] >= 0.5  # cup_serve wants the handle lift
    posterior = cup_bundle.lm.projector.class_posterior(torch.as_tensor(np.stack([c.latents for c in
                                                                                  weighed.candidates])))
    expected = choice_from_judgement(posterior @ fulfils)
    for decision in (weighed, decoded):
        np.testing.assert_allclose([c.score for c in decision.candidates], expected, rtol=1e-4, atol=1e-6)
        assert decision.chosen == int(expected.argmax())
    # from the readout: each mode narrated by its likeliest outcome, judged by its expected fulfilment
    assert [c.narration for c in weighed.candidates] == [outcomes[i] for i in posterior.argmax(-1).tolist()]
    np.testing.assert_allclose([c.p_success for c in weighed.candidates], posterior @ fulfils, rtol=1e-4, atol=1e-5)


def test_a_tasks_outcome_judgements_are_remembered_not_recomputed(cup_bundle, cup_env, monkeypatch):
    from models import steering

    cup_env.reset(12)
    plans, _ = BasePolicy(cup_env.task).sample(cup_env, "grasp", 12, np.random.default_rng(4))
    task = "Lift the mug by its handle, please."
    steer(cup_bundle, cup_env.observe(), plans, task, k=3)
    judged = []
    real = cup_bundle.verifier.check_many
    monkeypatch.setattr(cup_bundle.verifier, "check_many", lambda items, thr: judged.append(items) or real(items, thr))
    steer(cup_bundle, cup_env.observe(), plans, task, k=3)
    assert judged == []  # answered from the readout: the outcomes' verdicts were kept, no text judged
    steer(cup_bundle, cup_env.observe(), plans, "Lift the mug by its rim.", k=3)
    assert [len(items) for items in judged] == [1]  # a new task: its outcome narrations, once
    memo = steering._FULFILMENT[cup_bundle.verifier]
    assert {k[0] for k in memo} >= {(task, ()), ("Lift the mug by its rim.", ())}  # (task, no history)
