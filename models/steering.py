"""The FOREWARN method over a bundle: aggregate the policy's N plans into K modes, imagine each mode's
latent future with the world model, narrate it, choose the mode that fits the task and judge every
mode (abstain when none is judged acceptable). With a readout narrator, the choice weighs every
outcome the readout foresees for a mode by how well the verifier judges it to fulfil the task.

With a readout narrator and outcome weighing, a steer query is answered from what decides: each
mode's class posterior and the verifier's verdict on each class's outcome narration (remembered per
task), so nothing is decoded and no mode's text is judged. A mode is narrated by its likeliest
outcome; its p_success is its chance of fulfilling the task over the outcomes it foresees, and that is
what abstention reads. A query with `decode` asks for every mode's narration decoded by the LM and
judged as text, as the narrate endpoint does.

In an episode of several plans (a query's `history`: the narrations of the steps executed so far), each
candidate is judged after that history (a verifier that reads histories: the cross-encoder), and with a
bundle progress table (progress.json) the choice also weighs how far each candidate brings the task
beyond where the episode stands: of the acceptable candidates, the one with the most expected progress
wins, a step that fits but goes nowhere counting STALL_WEIGHT of a whole task.

`steer` decides for one observation. `run_batch` computes a batch of steer, narrate and verify queries
with one world-model rollout, one narration decode and one choose/judge pass, which is what the
service's engine runs; `imagine` is the world-model stage on its own (imagine, then keep the states the
LM reads)."""

from __future__ import annotations

import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from models.aggregate import aggregate_plans
from models.bundle import Bundle
from models.options import DEFAULT_K, DEFAULT_OPTIONS, STAGES, SteerOptions
from models.verifiers import MAX_OPTIONS, Checked, Verifier, choice_from_judgement
from models.world_model import WorldModel, downsample

QUERY_KINDS = ("steer", "narrate", "verify")

Observation = Mapping  # {"images": {camera: uint8 [H, W, 3]}, "proprio": float32 [D]}


@dataclass
class Query:
    """One item of a batch. steer: task, observation, plans [N,T,A], k. narrate: observation, plans.
    verify: task and either observation + plans or narrations."""

    kind: str
    task: str | None = None
    observation: Observation | None = None
    plans: np.ndarray | None = None
    narrations: Sequence[str] | None = None
    k: int | None = None
    history: Sequence[str] | None = None  # steer in an episode: its executed steps' narrations (None: no episode)
    reached: float = 0.0  # the progress the episode's last step reached
    decode: bool = False  # steer: decode and judge every mode's narration, even where the readout decides

    def __post_init__(self):
        if self.kind not in QUERY_KINDS:
            raise ValueError(f"kind: {self.kind!r} is not one of {QUERY_KINDS}")


@dataclass
class Candidate:
    plan: np.ndarray  # [T, A]: the mode's representative plan
    members: list[int]  # the input plans in this mode
    narration: str
    score: float  # choice probability
    p_success: float
    ok: bool  # p_success >= the threshold
    latents: np.ndarray  # [n_latents, D]: what the narrator read
    requirements: list[str] = field(default_factory=list)  # what the verifier checked, in the task's words
    violated: str | None = None  # the requirement judged violated (when not ok)
    progress: float | None = None  # how far along the task its step leaves the episode (with a progress table)


@dataclass
class Decision:
    """A steer query's answer: `chosen` indexes `candidates` (the best even when abstaining)."""

    chosen: int
    candidates: list[Candidate]
    abstain: bool  # no candidate is acceptable
    threshold: float
    stage_ms: dict[str, float] = field(default_factory=dict)

    @property
    def plan(self) -> np.ndarray:
        return self.candidates[self.chosen].plan


@dataclass
class Narrated:
    narrations: list[str]
    latents: list[np.ndarray]  # per plan [n_latents, D]
    stage_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Verdict:
    ok: bool
    p_success: float
    narration: str
    requirements: list[str] = field(default_factory=list)
    violated: str | None = None


@dataclass
class Verified:
    results: list[Verdict]
    threshold: float
    stage_ms: dict[str, float] = field(default_factory=dict)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000


@torch.no_grad()
def imagine(world_model: WorldModel, observations: Sequence[Observation], plans: Sequence[np.ndarray], n: int,
            chunk: int | None = None) -> list[torch.Tensor]:
    """Latent futures of each observation's plans [M_i, T, A], downsampled to n evenly spaced states:
    per observation float32 [M_i, n, D] on the CPU. All plans roll out together, `chunk` at a time."""
    device = world_model.device
    images = {cam: torch.from_numpy(np.stack([o["images"][cam] for o in observations])).to(device)
              for cam in world_model.cfg.cameras}
    proprio = torch.from_numpy(np.stack([np.asarray(o["proprio"], np.float32) for o in observations])).to(device)
    counts = [len(p) for p in plans]
    all_plans = torch.from_numpy(np.concatenate(plans)).to(device)
    owner = torch.repeat_interleave(torch.arange(len(plans)), torch.tensor(counts))
    step = chunk or max(1, len(all_plans))
    out = []
    for s in range(0, len(all_plans), step):
        lat = world_model.imagine_plans(images, proprio, all_plans[s:s + step], obs_index=owner[s:s + step])
        out.append(downsample(lat, n).float().cpu())
    return list(torch.cat(out).split(counts))


def _narrate(bundle: Bundle, latents: torch.Tensor, options: SteerOptions) -> list[str]:
    out = []
    for s in range(0, len(latents), options.chunk):
        out += bundle.narrator.narrate(latents[s:s + options.chunk], max_new_tokens=options.narration_tokens)
    return out


STALL_WEIGHT = 0.05  # what a step that fits but makes no progress is worth, in whole tasks of progress


def _check(verifier: Verifier, items: Sequence[tuple[str, list[str]]], threshold: float,
           histories: Sequence[Sequence[str]] | None = None) -> list[Checked]:
    """A check item takes at most MAX_OPTIONS narrations; longer ones are split into several items of
    one batched call and put back together. `histories`: per item, the episode's steps so far (read
    by a verifier that reads histories, else not given to it)."""
    parts, sizes, past = [], [], []
    for n, (task, narrations) in enumerate(items):
        chunks = [narrations[s:s + MAX_OPTIONS] for s in range(0, len(narrations), MAX_OPTIONS)]
        parts += [(task, c) for c in chunks]
        past += [histories[n] if histories is not None else ()] * len(chunks)
        sizes.append(len(chunks))
    in_context = getattr(verifier, "reads_history", False) and any(past)
    flat = (verifier.check_many(parts, threshold, past) if in_context else verifier.check_many(parts, threshold)
            ) if parts else []
    out, offset = [], 0
    for size in sizes:
        done = flat[offset:offset + size]
        out.append(Checked(done[0].requirements, torch.cat([c.p_success for c in done]),
                           [v for c in done for v in c.violated]))
        offset += size
    return out


_FULFILMENT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # verifier -> {(task, ...): p per class}
_FULFILMENT_LOCK = threading.Lock()
FULFILMENT_TASKS = 256  # tasks remembered per verifier: a robot repeats its task at every decision


Judged = tuple[str, tuple[str, ...]]  # (task, the episode's steps so far)


# the share of each candidate's class posterior whose classes get a verdict: a class left out holds
# under 1 - COVERAGE of every candidate's mass, so reading it as 0 moves no p_success by more than 0.01
COVERAGE = 0.99


def _likely_classes(posterior: torch.Tensor, coverage: float = COVERAGE) -> set[int]:
    """The classes that, likeliest first, make up `coverage` of some candidate's posterior [K, C]."""
    p, order = posterior.sort(-1, descending=True)
    before = p.cumsum(-1) - p  # each class's preceding mass: a class is kept while the mass before it falls short
    return set(order[before < coverage].tolist())


def _outcome_fulfilment(verifier: Verifier, tasks: Sequence[Judged], outcomes: Sequence[str], threshold: float,
                        wanted: Mapping[Judged, set[int]] | None = None) -> dict[Judged, Checked]:
    """{(task, history): the check of each outcome narration under the task, after the history (p_success
    [C], the requirement each violates)}. Only the classes in wanted[(task, history)] (every class when
    not given) need a verdict, and those judged before are remembered (least recently used first out):
    a repeated task costs no verifier work, an episode's step one pass over the classes its candidates
    may reach. A class never judged reads p_success 0."""
    n = len(outcomes)
    key = {t: (t, tuple(outcomes), threshold) for t in tasks}
    with _FULFILMENT_LOCK:
        memo = _FULFILMENT.setdefault(verifier, OrderedDict())
        known = {t: memo.get(key[t]) for t in dict.fromkeys(tasks)}
    todo = {}
    for t, k in known.items():
        have = set() if k is None else set(torch.nonzero(~k.p_success.isnan()).flatten().tolist())
        if missing := sorted((set(range(n)) if wanted is None else wanted[t]) - have):
            todo[t] = missing
    judged = _check(verifier, [(task, [outcomes[c] for c in cs]) for (task, _), cs in todo.items()], threshold,
                    [history for _, history in todo]) if todo else []
    for (t, classes), c in zip(todo.items(), judged, strict=True):
        old = known[t]
        p = old.p_success.clone() if old else torch.full((n,), float("nan"))
        violated = list(old.violated) if old else [None] * n
        p[classes] = c.p_success.float().cpu()
        for cls, v in zip(classes, c.violated, strict=True):
            violated[cls] = v
        known[t] = Checked(c.requirements, p, violated)
    with _FULFILMENT_LOCK:
        for t, k in known.items():
            memo[key[t]] = k
            memo.move_to_end(key[t])
        while len(memo) > FULFILMENT_TASKS:
            memo.popitem(last=False)
    return {t: Checked(k.requirements, k.p_success.nan_to_num(0.0), k.violated) for t, k in known.items()}


def _posterior(bundle: Bundle, latents: torch.Tensor) -> torch.Tensor:
    """[K, C] the readout's class posterior of each candidate (on the CPU)."""
    projector = bundle.narrator.lm.projector  # on the LM's device; the latents and verdicts are on the CPU
    return projector.class_posterior(latents.to(projector.classes.device)).cpu()


def _expected_fulfilment(posterior: torch.Tensor, fulfils: torch.Tensor) -> torch.Tensor:
    """[K] each candidate's chance of fulfilling the task over the outcomes its readout foresees: the
    class posterior weighted by each class narration's p_success. The narration names the likeliest
    outcome only; a rim grasp narrated as a handle lift at 0.6 is a worse choice than one at 0.99."""
    return posterior @ fulfils


def _progress_choice(posterior: torch.Tensor, fulfils: torch.Tensor, progress: torch.Tensor, reached: float,
                     ok: Sequence[bool]) -> torch.Tensor:
    """[K] choice probabilities in an episode: each candidate's expected progress past `reached` over the
    outcomes it foresees that fit (a fitting stall counts STALL_WEIGHT), among the acceptable candidates
    when there are any."""
    gain = fulfils * ((progress - reached).clamp(min=0) + STALL_WEIGHT)
    value = posterior @ gain
    if any(ok):
        value = value * torch.tensor(ok, dtype=value.dtype)
    return value / value.sum().clamp(min=1e-12)


@torch.inference_mode()
def run_batch(bundle: Bundle, queries: Sequence[Query], options: SteerOptions = DEFAULT_OPTIONS) -> list:
    """One answer per query: a Decision (steer), Narrated (narrate) or Verified (verify), each with
    its stage times. Stages shared by the batch count in full for every query that used them."""
    n = len(queries)
    stage = [dict.fromkeys(STAGES, 0.0) for _ in range(n)]
    cands: list[np.ndarray | None] = [None] * n
    members: list[list[list[int]] | None] = [None] * n
    for i, q in enumerate(queries):
        if q.kind == "steer":
            t0 = time.perf_counter()
            modes, labels = aggregate_plans(q.plans, q.k or DEFAULT_K, seed=options.aggregation_seed,
                                            representative=options.representative)
            cands[i], members[i] = modes, [np.flatnonzero(labels == c).tolist() for c in range(len(modes))]
            stage[i]["aggregate"] = _ms(t0)
        elif q.plans is not None:
            cands[i] = q.plans
    imagined = [i for i in range(n) if cands[i] is not None]
    steer = [i for i in range(n) if queries[i].kind == "steer"]
    weigh = bool(steer) and options.weigh_outcomes and bundle.verifier.choice_from_judge
    outcomes = bundle.narrator.outcome_narrations(options.narration_tokens) if weigh else []
    # read from the readout alone: narrated by the likeliest outcome class (nothing decoded), judged by the
    # posterior over the classes' verdicts (after the history); in an episode with a progress table, the
    # candidate that brings the task furthest is chosen
    readout = {i for i in steer if outcomes and not queries[i].decode}
    by_progress = {i for i in readout if queries[i].history is not None and bundle.progress is not None}

    latents: list[torch.Tensor | None] = [None] * n
    narrations: list[list[str] | None] = [None] * n
    posterior: dict[int, torch.Tensor] = {}
    if imagined:
        t0 = time.perf_counter()
        futures = imagine(bundle.world_model, [queries[i].observation for i in imagined], [cands[i] for i in imagined],
                          bundle.lm.n_latents, options.chunk)
        t_wm = _ms(t0)
        t0 = time.perf_counter()
        decoded = [i for i in imagined if i not in readout]
        flat = _narrate(bundle, torch.cat([futures[imagined.index(i)] for i in decoded]), options) if decoded else []
        t_narrate = _ms(t0)
        offset = 0
        for i, lat in zip(imagined, futures, strict=True):
            latents[i] = lat
            if i in readout:
                posterior[i] = _posterior(bundle, lat)
                narrations[i] = [outcomes[c] for c in posterior[i].argmax(-1).tolist()]
            else:
                narrations[i], offset = flat[offset:offset + len(lat)], offset + len(lat)
            stage[i]["world_model"], stage[i]["narrate"] = t_wm, t_narrate
    for i, q in enumerate(queries):
        if q.kind == "verify" and q.narrations is not None:
            narrations[i] = list(q.narrations)

    t0 = time.perf_counter()
    judged = [i for i in range(n) if queries[i].kind in ("steer", "verify") and i not in readout]
    history = {i: tuple(queries[i].history or ()) for i in range(n) if queries[i].kind in ("steer", "verify")}
    checked = (dict(zip(judged, _check(bundle.verifier, [(queries[i].task, narrations[i]) for i in judged],
                                       options.abstain_threshold, [history[i] for i in judged]), strict=True))
               if judged else {})
    wanted: dict[Judged, set[int]] = {}
    for i in steer if outcomes else ():
        if i not in posterior:
            posterior[i] = _posterior(bundle, latents[i])
        wanted.setdefault((queries[i].task, history[i]), set()).update(_likely_classes(posterior[i]))
    fulfils = _outcome_fulfilment(bundle.verifier, [(queries[i].task, history[i]) for i in steer], outcomes,
                                  options.abstain_threshold, wanted) if outcomes else {}
    classes = {i: fulfils[(queries[i].task, history[i])] for i in steer} if fulfils else {}
    p_success = {i: c.p_success for i, c in checked.items()}
    for i in steer:
        if i in readout:  # the readout's chance of fulfilling the task (after the history)
            p_success[i] = _expected_fulfilment(posterior[i], classes[i].p_success)
    if bundle.verifier.choice_from_judge:  # one verifier pass per decision
        scores = {i: _progress_choice(posterior[i], classes[i].p_success, bundle.progress, queries[i].reached,
                                      (p_success[i] >= options.abstain_threshold).tolist())
                  if i in by_progress else
                  choice_from_judgement(_expected_fulfilment(posterior[i], classes[i].p_success)
                                        if fulfils else p_success[i]) for i in steer}
    else:
        items = [(queries[i].task, narrations[i]) for i in steer]
        calibrate = bundle.verifier_spec.calibration_for([len(c) for _, c in items], options.calibration)
        scores = dict(zip(steer, bundle.verifier.choose_many(items, calibrate=calibrate), strict=True)) if steer else {}
    t_verify = _ms(t0)
    for i in history:
        stage[i]["verify"] = t_verify

    threshold = options.abstain_threshold
    out = []
    for i, q in enumerate(queries):
        if q.kind == "narrate":
            out.append(Narrated(narrations[i], list(latents[i].numpy()), stage[i]))
            continue
        p = p_success[i].float().tolist()
        if i in readout:  # judged by the readout: a failing candidate names what its likeliest outcome breaks
            likeliest = posterior[i].argmax(-1).tolist()
            checks = list(classes[i].requirements)
            violated = [(classes[i].violated[c] or q.task.strip()) if x < threshold else None
                        for x, c in zip(p, likeliest, strict=True)]
        else:
            checks, violated = list(checked[i].requirements), checked[i].violated
        if q.kind == "steer":
            score = scores[i].float().numpy()
            progress = (posterior[i] @ bundle.progress).tolist() if i in by_progress else [None] * len(cands[i])
            candidates = [Candidate(cands[i][c], members[i][c], narrations[i][c], float(score[c]), p[c],
                                    p[c] >= threshold, latents[i][c].numpy(), checks, violated[c], progress[c])
                          for c in range(len(cands[i]))]
            out.append(Decision(int(score.argmax()), candidates, not any(c.ok for c in candidates), threshold,
                                stage[i]))
        else:
            out.append(Verified([Verdict(x >= threshold, x, t, checks, v)
                                 for x, t, v in zip(p, narrations[i], violated, strict=True)], threshold, stage[i]))
    return out


def readout_p_success(bundle: Bundle, task: str, latents: torch.Tensor, options: SteerOptions = DEFAULT_OPTIONS,
                      history: Sequence[str] = ()) -> torch.Tensor:
    """[N] each latent window's chance of fulfilling `task` as a steer decision reads it from the readout
    (the class posterior over the classes' verdicts, nothing decoded), for a bundle whose narrator has a
    readout: what abstention and the failure monitor see."""
    outcomes = bundle.narrator.outcome_narrations(options.narration_tokens)
    posterior = _posterior(bundle, latents)
    judged = (task, tuple(history))
    fulfils = _outcome_fulfilment(bundle.verifier, [judged], outcomes, options.abstain_threshold,
                                  {judged: _likely_classes(posterior)})
    return _expected_fulfilment(posterior, fulfils[judged].p_success)


def steer(bundle: Bundle, observation: Observation, plans: np.ndarray, task: str, k: int = DEFAULT_K,
          options: SteerOptions = DEFAULT_OPTIONS, history: Sequence[str] | None = None,
          reached: float = 0.0) -> Decision:
    """Which of the policy's plans [N, T, A] (float32, the robot's units) fulfils `task` at this
    observation: the decision over the K modes of the plans; in an episode, after its steps `history`
    whose last reached progress `reached`."""
    return run_batch(bundle, [Query("steer", task, observation, np.asarray(plans, np.float32), k=k,
                                    history=history, reached=reached)], options)[0]
