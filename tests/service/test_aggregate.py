"""Plan aggregation: the vectorised DTW, DBA and k-means against tslearn (the paper's implementation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import adjusted_rand_score
from tslearn.barycenters import dtw_barycenter_averaging
from tslearn.clustering import TimeSeriesKMeans
from tslearn.metrics import cdist_dtw

from models.aggregate import _dba_step, aggregate_plans, dtw_distance, dtw_kmeans, pool_time, standardize


@pytest.mark.parametrize("n, t, k, s", [(7, 20, 3, 20), (5, 15, 2, 11), (4, 9, 3, 1), (2, 1, 2, 5)])
def test_dtw_distances_equal_tslearn(rng, n, t, k, s):
    x = rng.normal(size=(n, t, 3)).astype(np.float32)
    c = rng.normal(size=(k, s, 3)).astype(np.float32)
    np.testing.assert_allclose(dtw_distance(x, c), cdist_dtw(x, c), rtol=1e-5, atol=1e-5)


def test_one_dba_update_equals_tslearn(rng):
    x = rng.normal(size=(9, 24, 3)).astype(np.float32)
    init = x[:1].copy()
    mine = _dba_step(x, init, np.zeros(len(x), dtype=int))[0]
    ref = dtw_barycenter_averaging(x, barycenter_size=24, init_barycenter=init[0], max_iter=1)
    np.testing.assert_allclose(mine, ref, atol=1e-5)


def test_clusters_agree_with_tslearn_timeserieskmeans(rng, make):
    plans, truth = make.plans(rng, n=40, modes=4, t=32)
    _, labels = aggregate_plans(plans, 4, seed=0)
    ref = TimeSeriesKMeans(n_clusters=4, metric="dtw", random_state=0, max_iter=10).fit(plans).labels_
    assert adjusted_rand_score(ref, labels) >= 0.9
    assert adjusted_rand_score(truth, labels) >= 0.9


def test_plans_are_clustered_at_a_coarser_time_step_with_the_same_clusters(rng, make):
    x = np.arange(2 * 10 * 1, dtype=np.float32).reshape(2, 10, 1)
    pooled = pool_time(x, 4)  # f = 2: five windows of two steps
    np.testing.assert_allclose(pooled[0, :, 0], [0.5, 2.5, 4.5, 6.5, 8.5])
    np.testing.assert_allclose(pool_time(x, 3)[0, :, 0], [1, 4, 7, 9])  # f = 3, the last step repeated
    assert pool_time(x, 16) is x
    plans, truth = make.plans(rng, n=60, modes=4, t=64)
    full = dtw_kmeans(standardize(plans), 4, seed=0)[0]
    _, labels = aggregate_plans(plans, 4, seed=0)  # at CLUSTER_STEPS
    assert adjusted_rand_score(full, labels) >= 0.95 and adjusted_rand_score(truth, labels) >= 0.95


def test_modes_are_member_plans_or_averages_largest_cluster_first(rng, make):
    plans, _ = make.plans(rng, n=30, modes=3)
    plans = np.concatenate([plans, plans[:5] + 0.001])  # make mode sizes unequal
    medoids, labels = aggregate_plans(plans, 3)
    means, mean_labels = aggregate_plans(plans, 3, representative="mean")
    np.testing.assert_array_equal(labels, mean_labels)
    assert medoids.shape == (3, 64, 8) and labels.shape == (35,)
    sizes = np.bincount(labels, minlength=3)
    assert list(sizes) == sorted(sizes, reverse=True)
    for c in range(3):
        members = plans[labels == c]
        assert np.abs(members - medoids[c][None]).max(axis=(1, 2)).min() == 0  # one of its own members
        np.testing.assert_allclose(means[c], members.mean(0), atol=1e-5)
    with pytest.raises(ValueError, match="representative"):
        aggregate_plans(plans, 3, representative="centroid")


def test_a_loose_dimension_does_not_decide_the_clusters(rng, make):
    """As in the Cup task: the modes differ in small position offsets while one orientation component
    varies ten times more from sample to sample, independently of the mode."""
    plans, truth = make.plans(rng, n=60, modes=3, noise=0.02)
    plans *= 0.1
    plans[..., 6] = rng.normal(0, 0.5, size=(60, 1))
    raw_labels = dtw_kmeans(plans, 3, seed=0)[0]
    assert adjusted_rand_score(truth, raw_labels) < 0.5  # unscaled, the loose dimension decides
    _, labels = aggregate_plans(plans, 3)
    assert adjusted_rand_score(truth, labels) >= 0.95


def test_same_seed_same_answer_and_torch_in_torch_out(rng, make):
    plans, _ = make.plans(rng, n=20, modes=3)
    modes_np, labels_np = aggregate_plans(plans, 3, seed=1)
    modes_t, labels_t = aggregate_plans(torch.from_numpy(plans), 3, seed=1)
    assert isinstance(modes_t, torch.Tensor) and modes_t.dtype == torch.float32
    np.testing.assert_array_equal(labels_t.numpy(), labels_np)
    np.testing.assert_allclose(modes_t.numpy(), modes_np)


def test_n_at_most_k_is_not_aggregated(rng):
    plans = rng.normal(size=(4, 16, 8)).astype(np.float32)
    modes, labels = aggregate_plans(plans, 6)
    np.testing.assert_array_equal(modes, plans)
    np.testing.assert_array_equal(labels, np.arange(4))


@pytest.mark.parametrize("plans, k, match", [
    (np.zeros((4, 8)), 2, r"\[N,T,A\]"),
    (np.full((4, 8, 2), np.nan), 2, "NaN"),
    (np.zeros((4, 8, 2)), 0, "k must be"),
])
def test_bad_input_is_refused(plans, k, match):
    with pytest.raises(ValueError, match=match):
        aggregate_plans(plans, k)
