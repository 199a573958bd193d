"""The LM runtime's lossless serving paths: speculative greedy decoding from a DraftTable, and the
prefix KV cache, give exactly what plain greedy decoding and an uncached forward give."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
import torch

import models.cpu_load as cpu_load
from models.cpu_load import CpuShare
from models.lm_runtime import LatentLM
from models.speculative import DraftTable

CUP = Path(__file__).resolve().parents[2] / "bundles" / "cup"


@contextlib.contextmanager
def settings(lm: LatentLM, **values):
    old = {k: getattr(lm, k) for k in values}
    for k, v in values.items():
        setattr(lm, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(lm, k, v)


def count_forwards(lm: LatentLM):
    """Decoder forwards (one per batched step) recorded while the returned list is alive in a `with`."""
    causal = lm.model.get_base_model() if lm.has_adapters else lm.model
    calls = []
    return calls, causal.get_decoder().register_forward_hook(lambda *a: calls.append(1))


def plain_narrations(narrator, latents, max_new_tokens):
    with settings(narrator.lm, speculative=False, cache_prefix=False):
        return narrator.narrate(latents, max_new_tokens=max_new_tokens)


def recomputed_greedy(lm: LatentLM, ids, start, latents, max_new_tokens):
    """Greedy decoding without any cache: every step forwards the whole sequence again (one row)."""
    out = []
    with lm.inference("narrator"):
        for _ in range(max_new_tokens):
            embeds, mask, pos = lm.batch_inputs([ids + out], 0, latents, [start])
            nxt = int(lm.model(inputs_embeds=embeds, attention_mask=mask, position_ids=pos).logits[0, -1].argmax())
            out.append(nxt)
            if nxt in lm.stop_ids:
                break
    cut = next((i for i, t in enumerate(out) if t in lm.stop_ids), len(out))
    return lm.tokenizer.decode(out[:cut], skip_special_tokens=True).strip()


def test_draft_table_continues_what_it_saw_and_forgets_the_oldest():
    table = DraftTable(max_n=4, capacity=2)
    assert table.draft([], 5) == []
    table.add([5, 6, 7, 8, 2])
    assert table.draft([], 3) == [5, 6, 7]
    assert table.draft([9, 6, 7], 10) == [8, 2]  # the longest matching suffix decides ...
    assert table.draft([9, 6], 10) == []  # ... and one matching token is not enough
    table.add([5, 6, 9, 2])
    table.add([5, 6, 9, 2])  # seen again: counted once, kept as the newest
    assert len(table) == 2
    table.add([1, 1, 2])  # over capacity: [5, 6, 7, 8, 2] is forgotten
    assert len(table) == 2
    assert table.draft([5, 6], 3) == [9, 2]
    assert table.draft([6, 7], 2) == []


def test_draft_table_shrinks_its_drafts_where_they_are_mostly_rejected():
    table = DraftTable(low_draft=2)
    table.add(list(range(10, 40)))
    assert len(table.draft([], 16)) == 16
    table.record(300, 270)  # mostly right: drafts stay long
    assert len(table.draft([], 16)) == 16
    table.record(3000, 0)  # mostly wrong: short drafts, cheap to check
    assert table.acceptance < 0.2
    assert table.draft([], 16) == [10, 11]


def test_speculative_greedy_equals_plain_greedy_on_the_tiny_bundle(tiny):
    lm, narrator = tiny.lm, tiny.narrator
    torch.manual_seed(5)
    latents = torch.randn(5, lm.n_latents, lm.latent_dim) * 3
    reference = plain_narrations(narrator, latents, 12)
    assert len(set(reference)) > 1  # the rows differ, so a draft from one row is wrong for another
    ids, start = narrator.prompt()
    # an independent reference: no KV cache at all
    assert [recomputed_greedy(lm, ids, start, latents[i:i + 1], 12) for i in range(2)] == reference[:2]

    lm.memory.drafts.clear()
    assert narrator.narrate(latents, max_new_tokens=12) == reference  # cold: an empty table
    calls, hook = count_forwards(lm)
    try:
        assert narrator.narrate(latents, max_new_tokens=12) == reference  # warm: the table knows them
        assert narrator.narrate(latents.flip(0), max_new_tokens=12) == reference[::-1]  # drafts of other rows
        warm = len(calls)
        calls.clear()
        plain_narrations(narrator, latents, 12)
        plain_narrations(narrator, latents.flip(0), 12)
        plain = len(calls)
    finally:
        hook.remove()
    assert warm <= plain / 2  # the drafts were used: far fewer forwards than one per token

    # wrong drafts (other latents' narrations, then junk) never change the result, nor does a cap
    # below the drafts' length
    table = lm.memory.drafts["narrator"]
    for row in ([7] * 40, list(range(100, 140))):
        table.add(row)
    other = torch.randn(5, lm.n_latents, lm.latent_dim) * 3
    assert narrator.narrate(other, max_new_tokens=12) == plain_narrations(narrator, other, 12)
    assert narrator.narrate(latents, max_new_tokens=3) == plain_narrations(narrator, latents, 3)
    assert narrator.narrate(latents[:1], max_new_tokens=1) == plain_narrations(narrator, latents[:1], 1)


def test_speculative_greedy_equals_plain_greedy_on_real_smollm2_prompts(smollm2):
    """Text prompts of different lengths (left padding) on the real backbone; the table holds a
    right beginning that then goes wrong, so drafts are accepted in part."""
    model, tokenizer = smollm2
    lm = LatentLM(model, tokenizer, latent_dim=1).eval()
    seqs = [lm.encode(lm.render(q)) for q in ("Name three colours.", "What does a robot gripper do? One sentence.")]
    with torch.inference_mode(), settings(lm, speculative=False, cache_prefix=False):
        reference = lm.greedy(seqs, max_new_tokens=16)
    with torch.inference_mode():
        lm.memory.drafts.clear()
        first = lm.encode(reference[1])
        lm.memory.drafts.setdefault(None, DraftTable()).add(first[:5] + lm.encode(" nothing like it at all"))
        assert lm.greedy(seqs, max_new_tokens=16) == reference
        assert lm.greedy(seqs, max_new_tokens=16) == reference  # now drafted from its own output


@pytest.mark.skipif(not (CUP / "bundle.json").is_file(), reason="the shipped Cup bundle is not here")
def test_speculative_narration_of_the_shipped_narrator_equals_plain_greedy():
    import numpy as np

    from models.bundle import Bundle
    from models.world_model import downsample

    bundle = Bundle.load(CUP, device="cpu")
    lm, wm = bundle.lm, bundle.world_model
    rng = np.random.default_rng(0)
    low, high = (torch.tensor(v, dtype=torch.float32) for v in (wm.action_norm.low, wm.action_norm.high))
    plans = low + (high - low) * torch.from_numpy(rng.uniform(0.2, 0.8, (2, 64, len(low))).astype(np.float32))
    images = {c: torch.from_numpy(rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)) for c in wm.cfg.cameras}
    with torch.inference_mode():
        latents = downsample(wm.imagine_plans(images, torch.zeros(1, wm.cfg.proprio_dim), plans), lm.n_latents)
    reference = plain_narrations(bundle.narrator, latents, 32)
    assert all(reference)
    assert bundle.narrator.narrate(latents) == reference  # cold
    assert bundle.narrator.narrate(latents) == reference  # warm: drafted from the first run


def _scaled_weight(lm: LatentLM):
    """A base weight of the first layer: scaling it in place is what an optimiser step looks like."""
    return next(p for n, p in lm.model.named_parameters()
                if "layers.0.self_attn.k_proj" in n and n.endswith("weight") and "lora" not in n)


@pytest.mark.parametrize("cache", ["cache_prefix", "cache_scores"])
def test_runtime_caches_give_the_uncached_results_and_follow_weight_changes(tiny, cache):
    """The prefix KV cache and the remembered label scores, each alone: reuse gives what computing
    again gives, and an in-place change of the weights is never answered from a stale entry."""
    lm, verifier = tiny.lm, tiny.verifier
    task, narrations = "Please serve the cup of water to the guest", ["The robot waits.", "The robot lifts the cup."]
    off = {"cache_prefix": False, "cache_scores": False}
    lm.clear_prefix_cache()
    with settings(lm, **off):
        uncached = verifier.judge(task, narrations)
    with settings(lm, **{**off, cache: True}):
        cached = [verifier.judge(task, narrations) for _ in range(2)]  # computes, then reuses
    for c in cached:
        torch.testing.assert_close(c, uncached, rtol=0, atol=1e-6)
    weight = _scaled_weight(lm)
    with torch.no_grad():
        weight.mul_(3.0)
    try:
        with settings(lm, **off):
            changed = verifier.judge(task, narrations)
        assert (changed - uncached).abs().max() > 1e-4  # the change matters, so the check has teeth
        with settings(lm, **{**off, cache: True}):
            torch.testing.assert_close(verifier.judge(task, narrations), changed, rtol=0, atol=1e-6)
    finally:
        with torch.no_grad():
            weight.div_(3.0)
    lm.clear_prefix_cache()
    assert lm.prefix_cache_size() == 0


def test_a_repeated_judgement_runs_no_forward(tiny):
    lm, verifier = tiny.lm, tiny.verifier
    task, narrations = "Pick up the cup, the handle is hot", ["The robot waits.", "The robot tips the cup over."]
    lm.clear_prefix_cache()
    causal = lm.model.get_base_model()
    calls = []
    hook = causal.register_forward_hook(lambda *a: calls.append(1))
    try:
        first = verifier.judge(task, narrations)
        computed = len(calls)
        again = verifier.judge(task, narrations)
    finally:
        hook.remove()
    assert computed > 0 and len(calls) == computed
    torch.testing.assert_close(again, first, rtol=0, atol=0)


class _Clock:
    def __init__(self):
        self.wall = self.own = 0.0

    def monotonic(self):
        return self.wall

    def process_time(self):
        return self.own


def test_cpu_share_counts_the_cores_other_processes_keep_busy(monkeypatch):
    clock, busy = _Clock(), {"s": 0.0}
    monkeypatch.setattr(cpu_load, "time", clock)
    monkeypatch.setattr(cpu_load, "_busy_seconds", lambda cpus: busy["s"])
    share = CpuShare()
    share.cpus = {0, 1}
    assert share.threads(2) == 2  # the first look: nothing known, all cores
    clock.wall, clock.own, busy["s"] = 1.0, 1.8, 1.9  # 1 s: this process used 1.8 core-s of 1.9
    assert share.threads(2) == 2
    clock.wall, clock.own, busy["s"] = 2.0, 2.6, 3.9  # another process took 1.2 cores
    assert share.threads(2) == 1
    clock.wall, clock.own, busy["s"] = 2.1, 2.7, 4.0  # too short a window: the last answer holds
    assert share.threads(2) == 1
    clock.wall, clock.own, busy["s"] = 3.0, 4.5, 5.9  # alone again
    assert share.threads(2) == 2 and share.threads(1) == 1


def test_a_decode_beside_busy_cores_uses_fewer_threads_and_gives_them_back(tiny):
    lm, narrator = tiny.lm, tiny.narrator
    torch.manual_seed(7)
    latents = torch.randn(3, lm.n_latents, lm.latent_dim) * 3
    reference = plain_narrations(narrator, latents, 6)

    class Busy(CpuShare):  # other processes hold every core but one
        def threads(self, cap):
            return 1

    seen = []
    causal = lm.model.get_base_model()
    hook = causal.get_decoder().register_forward_hook(lambda *a: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with settings(lm, cpu_share=Busy()):
            assert narrator.narrate(latents, max_new_tokens=6) == reference
        assert torch.get_num_threads() == 2
    finally:
        hook.remove()
        torch.set_num_threads(before)
    assert seen and set(seen) == {1}


def test_a_busy_machine_cuts_torch_threads_for_the_block_and_gives_them_back():
    class Busy(CpuShare):
        def threads(self, cap):
            return 1

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with Busy().torch_threads():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
