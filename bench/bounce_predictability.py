"""Is a Fork bounce-out predictable from what is known when the place plan is chosen? Privileged state.

Each episode is a seeded Fork reset (the eval stream of sim/episode.py), a pick of the base policy's
drawn mode, then a place forced to the "high" mode, run without rendering. At the start of the place
phase it records the true simulator state (fork pose, lowest point and velocity, bowl, hand, the
fork's offset from the hand, grasped part) and the place plan (summaries, and the plan array itself),
then the place's outcome category. Releases that went high and ended "dropped_into_bowl" or
"bounced_out" are the classification rows: a class-weighted logistic regression on standardised
features and gradient-boosted trees, repeated stratified k-fold, against the majority class.

Chaos: for the high releases among the first --chaos-episodes episodes, the same place is rerun from a
snapshot of the same state, once as is (MuJoCo is deterministic: it must replay the outcome) and with
the plan's xy moved, or the held fork slid along its axis, by tiny distances; the flip rate
is how often the outcome changes. Writes bench/results/bounce_predictability.{json,md}.

    OMP_NUM_THREADS=1 python -m bench.bounce_predictability --episodes 400 --seed 0
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import time

import mujoco
import numpy as np
from tqdm import tqdm

from bench.results import RESULTS, add_arguments, document, table, write
from sim.env import TabletopEnv
from sim.episode import episode_seeds
from sim.policy import BasePolicy
from sim.scene import CONTROL_HZ

HIGH_OUTCOMES = ("dropped_into_bowl", "bounced_out")  # a high release that left the gripper
DELTAS_M = (1e-4, 1e-3, 1e-2)
DIRECTIONS = 2  # random directions per perturbation kind and size
KINDS = ("plan_xy", "fork_along_axis")
TREES = "gradient-boosted trees (depth 2, 150)"

_worker: dict = {}


def state_features(env: TabletopEnv, grasped_part: str) -> dict[str, float]:
    """The true state at the start of the place phase."""
    task = env.task
    pose = task.pose(env)
    hand = env.data.xpos[env.hand]
    bowl = env.data.xpos[env.model.body("bowl").id]
    adr = env.model.jnt_dofadr[env.model.joint("fork").id]
    offset = pose["pos"] - hand
    grip = pose["rot"].T @ (hand - pose["pos"])  # the hand in the fork's frame: where it is held
    return {
        "fork_x": pose["pos"][0], "fork_y": pose["pos"][1], "fork_z": pose["pos"][2],
        "fork_yaw_cos": math.cos(pose["yaw"]), "fork_yaw_sin": math.sin(pose["yaw"]),
        "fork_axis_z": pose["rot"][2, 0], "fork_side_z": pose["rot"][2, 1], "fork_up_z": pose["rot"][2, 2],
        "fork_lowest": pose["lowest"],
        "fork_speed": np.linalg.norm(env.data.qvel[adr:adr + 3]),
        "fork_spin": np.linalg.norm(env.data.qvel[adr + 3:adr + 6]),
        "bowl_x": bowl[0], "bowl_y": bowl[1],
        "hand_x": hand[0], "hand_y": hand[1], "hand_z": hand[2], "opening": env.proprio()[7],
        "offset_x": offset[0], "offset_y": offset[1], "offset_z": offset[2],
        "grip_along": grip[0], "grip_across": grip[1], "grip_up": grip[2],
        "held": float(task.held(env)), "grasped_tines": float(grasped_part == "tines"),
    }


def plan_features(plan: np.ndarray, state: dict[str, float]) -> dict[str, float]:
    """Summaries of the place plan, relative to the bowl: where the fork's middle is aimed, how high
    and when the fingers start opening, how fast the hand still moves then."""
    open_steps = np.flatnonzero(plan[:, 7] > 0)
    t_open = int(open_steps[0]) if len(open_steps) else len(plan)
    at_open = plan[min(t_open, len(plan) - 1)]
    before = plan[max(min(t_open, len(plan) - 1) - 1, 0)]
    target = plan[-1, :2]
    t_arrive = int(np.flatnonzero(np.linalg.norm(plan[:, :2] - target, axis=1) < 1e-4)[0])
    offset = np.array([state["offset_x"], state["offset_y"]])
    bowl = np.array([state["bowl_x"], state["bowl_y"]])
    aim = target + offset - bowl
    at_open_xy = at_open[:2] + offset - bowl
    hang = state["hand_z"] - state["fork_lowest"]
    return {
        "aim_dx": aim[0], "aim_dy": aim[1], "aim_r": np.linalg.norm(aim),
        "open_dx": at_open_xy[0], "open_dy": at_open_xy[1], "open_r": np.linalg.norm(at_open_xy),
        "release_hand_z": at_open[2], "release_lowest_z": at_open[2] - hang,
        "t_open": t_open, "t_arrive": t_arrive, "open_minus_arrive": t_open - t_arrive,
        "hand_speed_at_open": np.linalg.norm(at_open[:3] - before[:3]) * CONTROL_HZ,
    }


def rerun_place(env: TabletopEnv, snap, plan: np.ndarray, fork_slide: float = 0.0) -> str:
    """The place's outcome category from the snapshot, the held fork first slid along its own axis (a
    shift across the fingers would push it into them)."""
    env.restore(snap)
    if fork_slide:
        adr = env.model.jnt_qposadr[env.model.joint("fork").id]
        env.data.qpos[adr:adr + 3] += fork_slide * env.task.pose(env)["rot"][:, 0]
        mujoco.mj_forward(env.model, env.data)
    return env.execute(plan, "place").category


def perturbations(env: TabletopEnv, snap, plan: np.ndarray, rng: np.random.Generator) -> dict:
    """The replay's category, and the category of each tiny perturbation: every plan step moved in xy in
    a random direction, or the fork slid along its axis by a random sign."""
    runs = []
    for kind in KINDS:
        for delta in DELTAS_M:
            for _ in range(DIRECTIONS):
                if kind == "plan_xy":
                    angle = rng.uniform(0, 2 * math.pi)
                    moved = plan.copy()
                    moved[:, :2] += delta * np.array([math.cos(angle), math.sin(angle)])
                    category = rerun_place(env, snap, moved)
                else:
                    category = rerun_place(env, snap, plan, delta * rng.choice([-1.0, 1.0]))
                runs.append({"kind": kind, "delta_m": delta, "category": category})
    return {"replay": rerun_place(env, snap, plan), "runs": runs}


def simulate(env: TabletopEnv, policy: BasePolicy, seed: int, index: int, chaos: bool) -> dict:
    """One episode: seeded reset, a drawn pick, a high place; the state, plan and outcome of the place."""
    task = env.task
    scene, rng, _ = episode_seeds(seed, index, "eval")
    env.reset(scene)
    pick_mode = policy.draw_modes("pick", 1, rng)[0]
    pick = env.execute(task.plan(env, "pick", pick_mode, rng, policy.noise), "pick")
    state = state_features(env, pick.outcome["grasped_part"])
    snap = env.snapshot()
    plan = task.plan(env, "place", "high", rng, policy.noise)
    place = env.execute(plan, "place")
    row = {"episode": index, "pick_mode": pick_mode, "pick_category": pick.category,
           "place_category": place.category, "release_height": place.outcome["release_height"],
           "features": {k: float(v) for k, v in (state | plan_features(plan, state)).items()},
           "plan": plan.astype(np.float32)}
    if chaos and place.category in HIGH_OUTCOMES:
        row["chaos"] = perturbations(env, snap, plan, np.random.default_rng((seed, index)))
    return row


def _init_worker() -> None:
    env = TabletopEnv("fork")
    _worker.update(env=env, policy=BasePolicy(env.task))


def _simulate_job(job: tuple[int, int, bool]) -> dict:
    seed, index, chaos = job
    return simulate(_worker["env"], _worker["policy"], seed, index, chaos)


def simulate_all(episodes: int, seed: int, chaos_episodes: int, workers: int, progress: bool = True) -> list[dict]:
    """Every episode's row, in episode order; the same rows whatever the number of workers."""
    jobs = [(seed, i, i < chaos_episodes) for i in range(episodes)]
    pool = mp.get_context("spawn").Pool(workers, _init_worker) if workers > 1 else None
    if pool is None:
        _init_worker()
    try:
        done = pool.imap(_simulate_job, jobs) if pool else map(_simulate_job, jobs)
        return list(tqdm(done, total=episodes, desc="fork high places", unit="ep", disable=not progress))
    finally:
        if pool:
            pool.terminate()


def design(rows: list[dict], full_plan: bool) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Features and labels (1 = bounced out) of the high releases that left the gripper."""
    used = [r for r in rows if r["place_category"] in HIGH_OUTCOMES]
    names = list(used[0]["features"])
    x = np.array([[r["features"][n] for n in names] for r in used])
    if full_plan:
        x = np.hstack([x, np.stack([r["plan"].ravel() for r in used])])
        names += [f"plan_{t}_{d}" for t in range(used[0]["plan"].shape[0]) for d in range(used[0]["plan"].shape[1])]
    y = np.array([r["place_category"] == "bounced_out" for r in used], int)
    return x, y, names


def models(seed: int) -> dict:
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegressionCV
    from sklearn.model_selection import StratifiedKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    # the regularisation is chosen by an inner CV on each outer training fold; the trees are fixed a priori
    logistic = make_pipeline(StandardScaler(), LogisticRegressionCV(
        Cs=np.logspace(-3, 2, 8), l1_ratios=(0.0,), class_weight="balanced", scoring="roc_auc", max_iter=5000,
        use_legacy_attributes=False,
        cv=StratifiedKFold(4, shuffle=True, random_state=seed)))
    trees = GradientBoostingClassifier(n_estimators=150, max_depth=2, learning_rate=0.05, subsample=0.8,
                                       random_state=seed)
    return {"logistic (class-weighted, standardised)": logistic, TREES: trees}


def fit_balanced(name: str, model, x: np.ndarray, y: np.ndarray):
    """Fit with both classes weighted equally: the logistic regression by its class_weight, the trees by
    sample weights."""
    from sklearn.utils.class_weight import compute_sample_weight

    if name == TREES:
        return model.fit(x, y, sample_weight=compute_sample_weight("balanced", y))
    return model.fit(x, y)


def cross_validate(x: np.ndarray, y: np.ndarray, seed: int, folds: int, repeats: int) -> dict:
    """Per model: accuracy, balanced accuracy and AUC over repeated stratified folds (mean, std)."""
    from sklearn.base import clone
    from sklearn.metrics import accuracy_score, balanced_accuracy_score, roc_auc_score
    from sklearn.model_selection import RepeatedStratifiedKFold

    splits = list(RepeatedStratifiedKFold(n_splits=folds, n_repeats=repeats, random_state=seed).split(x, y))
    out = {}
    for name, model in models(seed).items():
        scores = {"accuracy": [], "balanced_accuracy": [], "auc": []}
        for train, test in splits:
            p = fit_balanced(name, clone(model), x[train], y[train]).predict_proba(x[test])[:, 1]
            scores["accuracy"].append(accuracy_score(y[test], p > 0.5))
            scores["balanced_accuracy"].append(balanced_accuracy_score(y[test], p > 0.5))
            scores["auc"].append(roc_auc_score(y[test], p))
        out[name] = {k: {"mean": round(float(np.mean(v)), 3), "std": round(float(np.std(v)), 3)}
                     for k, v in scores.items()}
    return out


def tree_importances(x: np.ndarray, y: np.ndarray, names: list[str], seed: int, top: int = 6) -> dict[str, float]:
    """The trees' impurity importances fitted on every row: which features the nonlinear model leans on."""
    trees = fit_balanced(TREES, models(seed)[TREES], x, y)
    order = np.argsort(trees.feature_importances_)[::-1][:top]
    return {names[i]: round(float(trees.feature_importances_[i]), 3) for i in order}


def flip_rates(rows: list[dict]) -> dict:
    """How often a perturbed rerun changes the outcome, per perturbation kind and size."""
    chaos = [r for r in rows if "chaos" in r]
    replayed = sum(r["chaos"]["replay"] == r["place_category"] for r in chaos)
    rates = {}
    for kind in KINDS:
        for delta in DELTAS_M:
            runs = [(r["place_category"], run["category"]) for r in chaos for run in r["chaos"]["runs"]
                    if run["kind"] == kind and run["delta_m"] == delta]
            flips = [before != after for before, after in runs]
            flipped_to: dict[str, int] = {}
            for before, after in runs:
                if before != after:
                    flipped_to[after] = flipped_to.get(after, 0) + 1
            episodes_flipped = [any(run["category"] != r["place_category"] for run in r["chaos"]["runs"]
                                    if run["kind"] == kind and run["delta_m"] == delta) for r in chaos]
            rates[f"{kind} {delta:g} m"] = {"reruns": len(flips), "flip_rate": round(float(np.mean(flips)), 3),
                                            "episodes_with_a_flip": round(float(np.mean(episodes_flipped)), 3),
                                            "flipped_to": flipped_to}
    bounce = float(np.mean([r["place_category"] == "bounced_out" for r in chaos]))
    chaotic = np.mean([any(run["category"] != r["place_category"] for run in r["chaos"]["runs"]
                           if run["delta_m"] == DELTAS_M[0]) for r in chaos])
    return {"episodes": len(chaos), "replays_identical": replayed, "bounce_rate": round(bounce, 3),
            "coin_flip_rate": round(2 * bounce * (1 - bounce), 3), "rates": rates,
            "episodes_flipped_by_smallest": round(float(chaotic), 3)}


def markdown(result: dict) -> str:
    s, cv, ch = result["setup"], result["classification"], result["chaos"]
    metrics = {"accuracy": "accuracy", "balanced_accuracy": "balanced accuracy", "auc": "AUC"}
    scores = [{"features": feats, "model": model,
               **{title: f"{m[k]['mean']:.3f} +- {m[k]['std']:.3f}" for k, title in metrics.items()}}
              for feats, per_model in cv["results"].items() for model, m in per_model.items()]
    flips = [{"perturbation": name, "replays": r["reruns"], "flip rate": f"{r['flip_rate']:.3f}",
              "episodes with a flip": f"{r['episodes_with_a_flip']:.3f}",
              "flipped to": ", ".join(f"{k} {v}" for k, v in r["flipped_to"].items()) or "-"}
             for name, r in ch["rates"].items()]
    return document(
        "Fork bounce-out predictability from privileged simulator state",
        f"{s['episodes']} Fork episodes (seed {s['seed']}, eval stream): the base policy's pick, then a place "
        f"forced to the high mode. {cv['rows']} high releases left the gripper: {cv['bounced_out']} bounced "
        f"out (rate {cv['bounce_rate']:.3f}). Other place outcomes: {s['other_outcomes']}.",
        f"Features at the start of the place phase: the true state and the plan's summaries "
        f"({cv['summary_features']} features), or those and the 64x8 plan array. Repeated stratified "
        f"{s['folds']}-fold CV x {s['repeats']}, mean +- std over folds. Majority-class baseline: accuracy "
        f"{cv['majority_accuracy']:.3f}, balanced accuracy 0.5, AUC 0.5.",
        table(scores),
        "Trees' top features (fit on all rows): " + ", ".join(f"{k} {v:.2f}" for k, v in cv["tree_importances"].items())
        + ". aim_*: the fork's middle at the plan's final xy target, relative to the bowl's centre (r: the "
        "distance); open_*: the fork's middle where the plan starts opening the fingers.",
        f"## Sensitivity to tiny perturbations ({ch['episodes']} high releases, bounce rate {ch['bounce_rate']:.3f})",
        f"Unperturbed replays from the snapshot with the same outcome: {ch['replays_identical']}/"
        f"{ch['episodes']}. plan_xy moves every step of the plan in xy by the distance in a random direction; "
        f"fork_along_axis slides the held fork along its own axis by it at the start ({DIRECTIONS} draws "
        f"each). If outcomes were independent draws at the bounce rate, replays would flip "
        f"{ch['coin_flip_rate']:.3f} of the time.",
        table(flips), "## Conclusion", result["conclusion"])


def conclusion(result: dict) -> str:
    """One or two sentences from the numbers: the best cross-validated AUC, the trees' leading features
    and how many high releases the smallest perturbation flips."""
    cv, ch = result["classification"], result["chaos"]
    model, feats, auc = max(((m, f, r["auc"]) for f, per in cv["results"].items() for m, r in per.items()),
                            key=lambda t: t[2]["mean"])
    small = max(ch["rates"][f"{kind} {DELTAS_M[0]:g} m"]["flip_rate"] for kind in KINDS)
    if small >= 0.5 * ch["coin_flip_rate"] or auc["mean"] < 0.65:
        verdict = "left to chance at the plan's resolution"
    elif auc["mean"] >= 0.8 and small < 0.1 * ch["coin_flip_rate"]:
        verdict = "predictable from the privileged state and the plan"
    else:
        verdict = "predictable in most high releases but left to chance in some"
    lead = ", ".join(list(cv["tree_importances"])[:2])
    return (f"A bounce-out is {verdict}: the best classifier ({model}, {feats}) reaches AUC {auc['mean']:.2f} "
            f"+- {auc['std']:.2f} (chance 0.5; bounce rate {cv['bounce_rate']:.2f}), leaning on {lead}. "
            f"A {DELTAS_M[0] * 1000:g} mm change of the plan or of the fork's place in the grip flips up to "
            f"{small:.2f} of replays (independent draws would flip {ch['coin_flip_rate']:.2f}) and flips at least "
            f"one of {2 * DIRECTIONS} replays in {round(ch['episodes_flipped_by_smallest'] * ch['episodes'])} of "
            f"{ch['episodes']} high releases: for those the outcome is chance at any resolution a plan or a "
            "camera has.")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=400)
    add_arguments(p, seed=0)
    p.add_argument("--chaos-episodes", type=int, default=60, help="the first N episodes' high releases are perturbed")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--workers", type=int, default=1, help="simulator processes (1: share the cores)")
    add_arguments(p, out=RESULTS / "bounce_predictability.json")
    args = p.parse_args(argv)

    t0 = time.time()
    rows = simulate_all(args.episodes, args.seed, args.chaos_episodes, args.workers)
    seconds_sim = time.time() - t0
    results = {}
    for label, full in (("state + plan summaries", False), ("state + plan summaries + plan array", True)):
        x, y, _ = design(rows, full)
        results[label] = cross_validate(x, y, args.seed, args.folds, args.repeats)
        print(label, json.dumps(results[label]), flush=True)
    x, y, summary_names = design(rows, False)
    others: dict[str, int] = {}
    for r in rows:
        if r["place_category"] not in HIGH_OUTCOMES:
            others[r["place_category"]] = others.get(r["place_category"], 0) + 1
    classification = {"rows": len(y), "bounced_out": int(y.sum()), "bounce_rate": round(float(y.mean()), 3),
                      "majority_accuracy": round(float(max(y.mean(), 1 - y.mean())), 3),
                      "summary_features": len(summary_names), "feature_names": summary_names,
                      "results": results, "tree_importances": tree_importances(x, y, summary_names, args.seed)}
    result = {"setup": {"episodes": args.episodes, "seed": args.seed, "folds": args.folds, "repeats": args.repeats,
                        "chaos_episodes": args.chaos_episodes, "deltas_m": list(DELTAS_M),
                        "other_outcomes": others, "simulation_seconds": round(seconds_sim, 1)},
              "classification": classification, "chaos": flip_rates(rows), "conclusion": "",
              "rows": [{k: v for k, v in r.items() if k != "plan"} for r in rows]}
    result["conclusion"] = conclusion(result)
    result["markdown"] = markdown(result)
    write(args.out, result, result["markdown"], indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
