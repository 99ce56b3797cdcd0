import numpy as np

from vadv2.contract.rerank import RerankedPlanner, softmax


class _Scores:
    """A planner-like session whose logits are a fixed function of the trajectories it is given:
    the sum of their waypoints plus a per-call offset (the first pass's error)."""

    def __init__(self, vocabulary: np.ndarray | None, error: float):
        self.vocabulary, self.error = vocabulary, error

    def run(self, names, feeds):
        cands = feeds["candidates"].sum(axis=(2, 3))  # (B, K)
        if self.vocabulary is None:  # rerank.onnx: the given trajectories only
            return [cands]
        vocab = np.broadcast_to(self.vocabulary.sum(axis=(1, 2)), (len(cands), len(self.vocabulary)))
        noise = self.error * np.cos(np.arange(vocab.shape[1]))  # deterministic, uneven
        both = softmax(np.concatenate([vocab + noise, cands + self.error], 1))
        n = vocab.shape[1]
        return [vocab + noise, both[:, :n], cands + self.error, both[:, n:]]


def test_the_top_entries_and_the_candidates_get_exact_logits_and_one_softmax_spans_all():
    rng = np.random.default_rng(0)
    vocab = rng.normal(0, 1, (50, 6, 2)).astype(np.float32)
    feeds = {"candidates": rng.normal(0, 1, (2, 3, 6, 2)).astype(np.float32)}
    exact = vocab.sum(axis=(1, 2))
    planner = RerankedPlanner(_Scores(vocab, 0.3), _Scores(None, 0.0), vocab, k=5)
    logits, probs, cand_logits, cand_probs = planner.run(None, feeds)
    first = _Scores(vocab, 0.3).run(None, feeds)[0]
    for row in range(2):
        top = np.argsort(-first[row])[:5]
        rest = np.setdiff1d(np.arange(50), top)
        np.testing.assert_allclose(logits[row, top], exact[top], rtol=1e-6)
        np.testing.assert_array_equal(logits[row, rest], first[row, rest])
    np.testing.assert_allclose(cand_logits, feeds["candidates"].sum(axis=(2, 3)), rtol=1e-6)
    np.testing.assert_allclose(probs.sum(1) + cand_probs.sum(1), 1.0, rtol=1e-6)
    ref = softmax(np.concatenate([logits, cand_logits], 1))
    np.testing.assert_allclose(np.concatenate([probs, cand_probs], 1), ref, rtol=1e-6)


def test_k_above_the_vocabulary_rescores_everything():
    rng = np.random.default_rng(1)
    vocab = rng.normal(0, 1, (7, 6, 2)).astype(np.float32)
    feeds = {"candidates": np.zeros((1, 0, 6, 2), np.float32)}
    logits, probs, cand_logits, _ = RerankedPlanner(_Scores(vocab, 0.5), _Scores(None, 0.0), vocab, k=64).run(
        None, feeds
    )
    np.testing.assert_allclose(logits[0], vocab.sum(axis=(1, 2)), rtol=1e-6)
    assert cand_logits.shape == (1, 0) and abs(probs.sum() - 1.0) < 1e-6
