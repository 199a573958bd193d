"""Plan aggregation: N sampled action plans -> K behaviour modes by k-means under dynamic time warping.

FOREWARN (appendix, "Action plan aggregation") clusters 100 plans into 6 modes with tslearn's
TimeSeriesKMeans(metric="dtw") and uses each cluster's average trajectory as the aggregated plan. This
is the same algorithm (k-means++ seeding, DTW assignment, DBA barycenters as centroids), vectorised:
the DTW of every (plan, centroid) pair is one wavefront over the anti-diagonals of the [N,K,T,T] cost
tensor, and the DBA alignment paths of all plans are traced back together, so N=100, T=64, A=8, K=6
takes tens of milliseconds in numpy instead of seconds. Three departures, all measured in the Cup
task (see aggregate_plans): dimensions are standardised before clustering, plans are clustered at a
coarser time step, and a mode is the cluster's medoid rather than its average.
"""

from __future__ import annotations

import numpy as np

INF = np.float32(np.inf)


def _augment(x: np.ndarray, side: str) -> np.ndarray:
    """Append columns so that one matmul gives squared distances: [x, |x|^2, 1] . [-2c, 1, |c|^2]."""
    sq = (x * x).sum(-1, keepdims=True)
    one = np.ones_like(sq)
    return np.concatenate([x, sq, one] if side == "left" else [-2 * x, one, sq], axis=-1)


def pairwise_cost(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Squared euclidean cost of every series step against every centroid step, laid out for the
    wavefront: [N,T,A], [K,S,A] -> [T,S,K,N] (cost[i, j, k, n] = |x[n,i] - c[k,j]|^2)."""
    xa = _augment(x, "left").transpose(1, 2, 0)  # [T, A+2, N]
    ca = _augment(c, "right").transpose(1, 0, 2).reshape(1, -1, xa.shape[1])  # [1, S*K, A+2]
    cost = np.matmul(ca, xa).reshape(x.shape[1], c.shape[1], c.shape[0], x.shape[0])
    return np.maximum(cost, 0, out=cost)


def dtw_accumulate(cost: np.ndarray, keep: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Cumulative DTW cost of many pairs at once. cost [T,S,*pairs] -> (total squared cost [*pairs],
    and with keep=True every anti-diagonal of the accumulated matrix, [T+S-1, T+1, *pairs], where
    R[i, j] sits at [i + j, i + 1] and row 0 is an inf pad for i = -1).

    The wavefront walks the anti-diagonals d = i + j; all cells of one diagonal depend only on the two
    before it, so each step is three array ops over (band of i) x pairs. The diagonal of the cost is
    a strided slice of its [T*S, pairs] view (step S-1), so nothing is gathered or copied."""
    t, s = cost.shape[:2]
    pairs = cost.shape[2:]
    flat = np.ascontiguousarray(cost).reshape(t * s, -1)
    m = flat.shape[1]
    if keep:
        hist = np.full((t + s - 1, t + 1, m), INF, dtype=cost.dtype)
        bufs = None
    else:
        # three rotating diagonals suffice: the band only moves forward, so cells a buffer held three
        # diagonals ago are never read again, and cells past the band were never written (inf)
        bufs = [np.full((t + 1, m), INF, dtype=cost.dtype) for _ in range(3)]
    prev2 = bufs[0] if bufs else np.full((t + 1, m), INF, dtype=cost.dtype)
    prev1 = hist[0] if keep else bufs[1]
    prev1[1] = flat[0]
    for d in range(1, t + s - 1):
        cur = hist[d] if keep else bufs[(d + 1) % 3]
        lo, hi = max(0, d - s + 1), min(d, t - 1)
        # R[i,j] = cost[i,j] + min(R[i-1,j], R[i,j-1], R[i-1,j-1]): cells (d-1, i-1), (d-1, i), (d-2, i-1)
        band = cur[lo + 1:hi + 2]
        np.minimum(prev1[lo:hi + 1], prev1[lo + 1:hi + 2], out=band)
        np.minimum(band, prev2[lo:hi + 1], out=band)
        band += flat[d + lo * (s - 1):d + hi * (s - 1) + 1:max(s - 1, 1)]
        prev2, prev1 = prev1, cur
    total = prev1[t].reshape(pairs)
    return total, (hist.reshape(t + s - 1, t + 1, *pairs) if keep else None)


def dtw_distance(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """DTW distance (sqrt of the summed squared step costs, as tslearn's `dtw`) [N,T,A],[K,S,A] -> [N,K]."""
    total, _ = dtw_accumulate(pairwise_cost(x, c))  # [K, N]
    return np.sqrt(total).T


def _dba_step(x: np.ndarray, centroids: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """One DBA update: align every series to its own centroid, then set each centroid step to the mean
    of the series steps aligned to it (Petitjean et al. 2011, as tslearn's dtw_barycenter_averaging)."""
    n, t, a = x.shape
    k, s, _ = centroids.shape
    own = centroids[labels]  # [N,S,A]
    cost = np.matmul(_augment(x, "left"), _augment(own, "right").transpose(0, 2, 1))  # [N,T,S]
    _, acc = dtw_accumulate(np.maximum(cost, 0).transpose(1, 2, 0), keep=True)  # [T+S-1, T+1, N]
    idx = np.arange(n)

    def acc_at(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        ok = (i >= 0) & (j >= 0)
        return np.where(ok, acc[np.maximum(i + j, 0), i + 1, idx], INF)

    i = np.full(n, t - 1)
    j = np.full(n, s - 1)
    steps_i, steps_j, steps_n = [i.copy()], [j.copy()], [idx]
    active = (i > 0) | (j > 0)
    while active.any():
        # predecessor choice in tslearn's order: diagonal, up, left (ties go to the diagonal)
        choice = np.argmin(np.stack([acc_at(i - 1, j - 1), acc_at(i - 1, j), acc_at(i, j - 1)]), axis=0)
        i = i - ((choice <= 1) & active)
        j = j - ((choice != 1) & active)
        steps_i.append(i[active])
        steps_j.append(j[active])
        steps_n.append(idx[active])
        active = (i > 0) | (j > 0)
    pi, pj, pn = np.concatenate(steps_i), np.concatenate(steps_j), np.concatenate(steps_n)
    slot = labels[pn] * s + pj
    counts = np.bincount(slot, minlength=k * s).astype(x.dtype)
    sums = np.zeros((k * s, a), dtype=x.dtype)
    np.add.at(sums, slot, x[pn, pi])
    updated = sums / np.maximum(counts, 1)[:, None]
    return np.where(counts[:, None] > 0, updated, centroids.reshape(k * s, a)).reshape(k, s, a)


def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding under DTW (as scikit-learn's): draw 2 + log(k) candidates with
    probability proportional to the squared DTW distance to the nearest centroid so far, keep the one
    that lowers the total the most."""
    n = len(x)
    trials = 2 + int(np.log(k))
    chosen = [int(rng.integers(n))]
    nearest = dtw_accumulate(pairwise_cost(x, x[chosen[-1]][None]))[0][0]  # [N] squared distances
    for _ in range(1, k):
        weights = nearest.astype(np.float64)
        weights = weights / weights.sum() if weights.sum() > 0 else np.full(n, 1 / n)
        candidates = rng.choice(n, size=trials, p=weights)
        dist = np.minimum(nearest[None], dtw_accumulate(pairwise_cost(x, x[candidates]))[0])  # [trials, N]
        best = int(dist.sum(1).argmin())
        chosen.append(int(candidates[best]))
        nearest = dist[best]
    return x[chosen].copy()


def dtw_kmeans(x: np.ndarray, k: int, seed: int = 0, max_iter: int = 30, dba_iter: int = 2
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DTW k-means of [N,T,A] series into k clusters -> (labels [N], barycenters [k,T,A], squared DTW
    distances of every series to every barycenter [N,k])."""
    rng = np.random.default_rng(seed)
    centroids = _kmeans_pp(x, k, rng)
    labels = np.full(len(x), -1)
    converged = False
    for _ in range(max_iter):
        sq = dtw_accumulate(pairwise_cost(x, centroids))[0].T  # [N,K] squared DTW distances
        new = sq.argmin(1)
        for empty in np.setdiff1d(np.arange(k), new):  # an empty cluster takes the worst-fitting plan
            worst = int(sq[np.arange(len(x)), new].argmax())
            new[worst] = empty
            centroids[empty] = x[worst]
            sq[worst] = INF
            sq[worst, empty] = 0
        if converged := np.array_equal(new, labels):
            break
        labels = new
        for _ in range(dba_iter):
            centroids = _dba_step(x, centroids, labels)
    if not converged:  # the distances to the last centroids
        sq = dtw_accumulate(pairwise_cost(x, centroids))[0].T
    return labels, centroids, sq


REPRESENTATIVES = ("medoid", "mean")
# DTW k-means sees each plan averaged down to about this many steps. The DTW wavefront costs grow with
# T^2 (cells) and T (sequential diagonals): on 20 simulator Cup requests (N=100, T=64) clustering at
# 16 steps took 12 ms against 64 ms at full length, with the same clusters (ARI 0.98 between the two,
# and 0.876 against 0.882 to tslearn's on the same standardised plans).
CLUSTER_STEPS = 16


def standardize(x: np.ndarray) -> np.ndarray:
    """Each action dimension to zero mean and unit spread over all plans and steps, so that the
    distance weighs every dimension alike: in raw units one loose quaternion component (spread 0.46
    against 0.03-0.08 m for positions in the Cup task) decides the clusters, and they mix modes.
    Constant dimensions stay as they are (centred)."""
    flat = x.reshape(-1, x.shape[-1])
    scale = flat.std(0)
    return (x - flat.mean(0)) / np.where(scale > 1e-8, scale, 1.0)


def pool_time(x: np.ndarray, steps: int) -> np.ndarray:
    """[N,T,A] -> [N,ceil(T/f),A]: means of f = T // steps consecutive steps (the last window is
    padded with the final step); plans of at most `steps` steps stay as they are."""
    n, t, a = x.shape
    f = max(1, t // steps)
    if f == 1:
        return x
    s = -(-t // f)
    padded = np.concatenate([x, np.repeat(x[:, -1:], s * f - t, axis=1)], axis=1)
    return padded.reshape(n, s, f, a).mean(2)


def aggregate_plans(plans, k: int, seed: int = 0, representative: str = "medoid"):
    """N plans [N,T,A] -> (modes [K',T,A], labels [N]) with K' = min(k, N).

    Plans are clustered by DTW k-means on standardised dimensions, averaged down to about
    CLUSTER_STEPS time steps. Each mode is one plan per cluster,
    ordered by cluster size, largest first: `medoid` (default) the member nearest the cluster's DTW
    barycenter, so the plan imagined, judged and executed is one the policy actually sampled;
    `mean` the per-cluster euclidean average of the members (the paper's aggregated plan), which
    can fall between behaviours (in the Cup task, averaged handle grasps often tip the mug). With
    N <= k every plan is its own mode. Accepts numpy or torch and answers in kind (torch: same dtype
    and device)."""
    if representative not in REPRESENTATIVES:
        raise ValueError(f"representative must be one of {REPRESENTATIVES}, got {representative!r}")
    torch_in = type(plans).__module__.startswith("torch")
    x = (plans.detach().cpu().float().numpy() if torch_in else np.asarray(plans, dtype=np.float32))
    if x.ndim != 3 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"plans must have shape [N,T,A] with N, T >= 1, got {list(x.shape)}")
    if not np.isfinite(x).all():
        raise ValueError("plans contain NaN or Inf")
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = x.shape[0]
    if n <= k:
        modes, labels = x.copy(), np.arange(n)
    else:
        z = pool_time(standardize(x), CLUSTER_STEPS).astype(np.float32)
        labels, _, sq = dtw_kmeans(z, int(k), seed=seed)
        sizes = np.bincount(labels, minlength=k)
        order = np.argsort(-sizes, kind="stable")  # relabel: largest cluster first
        labels = np.argsort(order)[labels]
        if representative == "medoid":
            own = np.where(labels[:, None] == np.arange(k)[None], sq[:, order], np.inf)  # [N, K]
            modes = x[own.argmin(0)].copy()
        else:
            sums = np.zeros((k, *x.shape[1:]), dtype=np.float64)
            np.add.at(sums, labels, x)
            modes = (sums / sizes[order][:, None, None]).astype(np.float32)
    if torch_in:
        import torch

        return (torch.from_numpy(modes).to(device=plans.device, dtype=plans.dtype),
                torch.from_numpy(labels).to(device=plans.device))
    return modes, labels
