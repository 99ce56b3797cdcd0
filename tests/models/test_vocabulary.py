import numpy as np
import pytest

from vadv2.models.vocabulary import (
    best_match,
    build_vocabulary,
    discretization_error,
    furthest_trajectory_sampling,
    furthest_trajectory_sampling_reference,
    load_vocabulary,
    save_vocabulary,
)


def demos(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(count, 6, 2)).cumsum(1).astype(np.float32) * 5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fts_matches_literal_algorithm_1(seed):
    actions = demos(300, seed)
    fast = furthest_trajectory_sampling(actions, 40, seed=seed)
    ref = furthest_trajectory_sampling_reference(actions, 40, seed=seed)
    np.testing.assert_array_equal(fast, ref)
    assert len(set(fast.tolist())) == 40


def test_fts_picks_far_endpoints_first():
    # Four corners and a dense cluster at the origin: after the random first pick, FTS must take
    # the extreme endpoints before any point inside the cluster.
    corners = np.array([[100, 100], [-100, 100], [100, -100], [-100, -100]], np.float32)
    cluster = np.random.default_rng(0).normal(size=(50, 2)).astype(np.float32)
    ends = np.concatenate([corners, cluster])
    actions = np.repeat(ends[:, None, :], 6, axis=1)
    picked = furthest_trajectory_sampling(actions, 5, seed=3)
    assert set(range(4)) <= set(picked.tolist())


def test_best_match_and_error_are_zero_on_members():
    actions = demos(200)
    vocab = build_vocabulary(actions, 50, "fts")
    members = vocab[:10]
    np.testing.assert_array_equal(vocab[best_match(members, vocab)], members)
    report = discretization_error(actions, vocab)
    assert 0 < report["avg_l2"] <= report["max_l2"] <= report["worst_l2"]
    assert discretization_error(vocab, vocab)["worst_l2"] == 0


def test_best_match_against_brute_force():
    actions, vocab = demos(123, 1), demos(37, 2)
    brute = np.argmin(((actions[:, None] - vocab[None]) ** 2).sum((-1, -2)), axis=1)
    np.testing.assert_array_equal(best_match(actions, vocab, chunk=10), brute)


def test_kmeans_has_lower_error_than_random_centres():
    actions = demos(2000)
    km = build_vocabulary(actions, 32, "kmeans")
    rand = actions[np.random.default_rng(0).choice(2000, 32, replace=False)]
    assert km.shape == (32, 6, 2)
    assert discretization_error(actions, km)["avg_l2"] < discretization_error(actions, rand)["avg_l2"]


def test_kmedoids_draws_demonstrations_where_they_are_dense():
    # A dense cluster of ordinary drives and a sparse spread of rare manoeuvres: FTS spends its
    # entries on the rare ones; k-medoids places them by density and still picks driven trajectories.
    rng = np.random.default_rng(0)
    common = rng.normal(size=(1900, 6, 2)).astype(np.float32) * 0.5 + np.linspace(5, 30, 6)[:, None]
    rare = rng.normal(size=(100, 6, 2)).astype(np.float32) * 20
    actions = np.concatenate([common, rare]).astype(np.float32)
    medoids = build_vocabulary(actions, 32, "kmedoids")
    flat = actions.reshape(len(actions), -1)
    assert all((flat == entry.reshape(-1)).all(axis=1).any() for entry in medoids)
    error = {
        m: discretization_error(actions, build_vocabulary(actions, 32, m))["avg_l2"]
        for m in ("fts", "kmeans")
    }
    assert error["kmeans"] <= discretization_error(actions, medoids)["avg_l2"] < error["fts"]


def test_vocabulary_file_round_trip(tmp_path):
    vocab = demos(16)
    path = save_vocabulary(tmp_path / "vocab", vocab, dt=0.5, metadata={"method": "fts"})
    loaded, meta = load_vocabulary(path)
    np.testing.assert_array_equal(loaded, vocab)
    assert (
        meta["shape"] == [16, 6, 2]
        and meta["dt"] == 0.5
        and meta["method"] == "fts"
        and "x forward" in meta["frame"]
    )


def test_vocabulary_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, T, 2\)"):
        save_vocabulary(tmp_path / "v", np.zeros((4, 6, 3)), 0.5)
    bad = demos(4)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        save_vocabulary(tmp_path / "v", bad, 0.5)
    with pytest.raises(ValueError, match="cannot pick"):
        furthest_trajectory_sampling(demos(3), 4)
