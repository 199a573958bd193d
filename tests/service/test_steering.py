"""models.steering in process: the same decision as the HTTP endpoint for the same bundle, settings
and request, and the stage structure the service reports."""

from __future__ import annotations

import httpx
import numpy as np
from forewarn_wire import codec

from models.steering import Decision, Query, run_batch, steer


def test_steer_in_process_decides_as_the_http_endpoint(server, bundle, rng, make):
    settings = server.app.state.settings
    body = make.steer(rng, n=12, **{"return": {"plans": True, "latents": True}})
    r = httpx.post(f"{server.url}/steer", content=codec.encode_msgpack(body), timeout=60,
                   headers={"Content-Type": codec.MSGPACK, "Accept": codec.MSGPACK})
    assert r.status_code == 200, r.text
    served = codec.decode_msgpack(r.content)

    decision = steer(bundle, body["observation"], body["plans"], body["task"], settings.default_k,
                     settings.steer_options())
    assert isinstance(decision, Decision)
    assert (decision.chosen, decision.abstain, decision.threshold) == (served["chosen"], served["abstain"],
                                                                       served["threshold"])
    np.testing.assert_array_equal(decision.plan, served["plan"])
    assert len(decision.candidates) == len(served["candidates"]) == settings.default_k
    for mine, theirs in zip(decision.candidates, served["candidates"], strict=True):
        assert (mine.members, mine.narration, mine.ok) == (theirs["members"], theirs["narration"], theirs["ok"])
        np.testing.assert_array_equal(mine.plan, theirs["plan"])
        np.testing.assert_allclose(mine.latents, theirs["latents"], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose([mine.score, mine.p_success], [theirs["score"], theirs["p_success"]],
                                   rtol=1e-5, atol=1e-6)
    assert set(decision.stage_ms) == set(served["timings_ms"]) - {"queue", "total"}


def test_a_batch_answers_each_query_as_it_would_alone(bundle, rng, make):
    body = make.steer(rng, n=9)
    obs, plans = body["observation"], body["plans"]
    queries = [Query("steer", body["task"], obs, plans, k=3), Query("narrate", observation=obs, plans=plans[:2]),
               Query("verify", body["task"], narrations=["the robot lifts the cup", "the robot waits"])]
    together = run_batch(bundle, queries)
    alone = [run_batch(bundle, [q])[0] for q in queries]
    assert together[0].chosen == alone[0].chosen
    assert [c.narration for c in together[0].candidates] == [c.narration for c in alone[0].candidates]
    assert together[1].narrations == alone[1].narrations and len(together[1].latents) == 2
    assert [v.narration for v in together[2].results] == ["the robot lifts the cup", "the robot waits"]
    np.testing.assert_allclose([v.p_success for v in together[2].results], [v.p_success for v in alone[2].results],
                               rtol=1e-5, atol=1e-6)


def test_a_verifier_that_chooses_by_judging_is_run_once_and_its_choice_kept(bundle, rng, make):
    from models.bundle import Bundle

    judging = Bundle.load(bundle.path, device="cpu", verifier={"kind": "verifier", "choice_method": "judge"})
    assert judging.verifier.choice_from_judge and not bundle.verifier.choice_from_judge
    body = make.steer(rng, n=9)
    decision = steer(judging, body["observation"], body["plans"], body["task"], k=3)
    narrations = [c.narration for c in decision.candidates]
    # the scores derived from the one judge pass are what choose() itself answers
    np.testing.assert_allclose([c.score for c in decision.candidates],
                               judging.verifier.choose(body["task"], narrations).numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([c.p_success for c in decision.candidates],
                               judging.verifier.judge(body["task"], narrations).numpy(), rtol=1e-5, atol=1e-6)
    assert decision.chosen == int(np.argmax([c.score for c in decision.candidates]))


def test_in_an_episode_the_step_that_advances_the_task_beats_a_fitting_stall():
    """Two candidates both fit (class p 0.99 and 0.9); the first foresees a class where the episode
    already stands, the second one further along: the second is chosen. A candidate that is not
    acceptable is never chosen over an acceptable one, however far it would go."""
    import torch

    from models.steering import _progress_choice

    posterior = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    fits = torch.tensor([0.99, 0.9, 0.2])
    progress = torch.tensor([0.4, 0.7, 1.0])
    score = _progress_choice(posterior, fits, progress, reached=0.4, ok=[True, True, False])
    assert int(score.argmax()) == 1
    assert float(score[2]) == 0.0
    assert abs(float(score.sum()) - 1.0) < 1e-6
    nothing_fits = _progress_choice(posterior, fits, progress, reached=0.4, ok=[False, False, False])
    assert int(nothing_fits.argmax()) == 1  # still ranked (the decision abstains, naming the best)
