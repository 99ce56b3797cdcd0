"""The int8_rerank planner: a cheap first pass over every trajectory, an exact rescoring of the few
that decide the answer.

The dynamically quantised planner (planner.int8.onnx) scores the whole vocabulary; its ranking
is right up to near-ties, but its logits move by up to a few tenths, enough to swap the top of a
near-tied ranking and to move the top-1 probability that switching reads. So the RERANK_K
entries it ranks highest, and the request's own candidates, are scored again by the fp32 decoder
(rerank.onnx: the planner without the vocabulary, on the given trajectories only) and their
logits replace the first pass's. The distribution stays one softmax over all N + K entries, as
planner.onnx's: the top entries' logits are fp32's, the tail's the first pass's, whose errors
only move the normaliser a little. The outputs are planner.onnx's four, so the engine, the
exporter's parity check and the benchmark run it as they run a planner session.

Used by the service (engine) and the exporter (parity gate), so it lives in the contract: numpy
and onnxruntime only.
"""

from __future__ import annotations

import numpy as np

# Rescored entries: the fp32 top-1 has been inside the int8 top-64 in every validation scene
# measured, and rescoring 64 costs ~2 % of scoring 4,096.
RERANK_K = 64


def softmax(x: np.ndarray) -> np.ndarray:
    """Row softmax in float64 (the tail of 4,096 small terms), returned as float32."""
    z = x.astype(np.float64) - x.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=-1, keepdims=True)).astype(np.float32)


class RerankedPlanner:
    """first_pass: a planner.onnx-like session; rerank: a rerank.onnx session; vocabulary (N, T, 2).
    `run` has an onnxruntime session's signature and planner.onnx's outputs: logits (B, N),
    probabilities (B, N), candidate_logits (B, K), candidate_probabilities (B, K)."""

    def __init__(self, first_pass, rerank, vocabulary: np.ndarray, k: int = RERANK_K):
        self.first_pass, self.rerank, self.vocabulary, self.k = first_pass, rerank, vocabulary, k

    def run(self, output_names, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        logits, _, cand_logits, _ = self.first_pass.run(None, feeds)
        b, n = logits.shape
        k = min(self.k, n)
        top = np.argpartition(-logits, k - 1, axis=1)[:, :k]  # (B, k) the first pass's best, unordered
        candidates = feeds["candidates"]  # (B, K, T, 2)
        rescore = np.concatenate([self.vocabulary[top], candidates], axis=1)  # (B, k + K, T, 2)
        exact = self.rerank.run(None, {**feeds, "candidates": rescore.astype(np.float32)})[0]  # (B, k + K)
        logits = logits.copy()
        np.put_along_axis(logits, top, exact[:, :k], axis=1)
        cand_logits = exact[:, k:]
        probs = softmax(np.concatenate([logits, cand_logits], axis=1))  # (B, N + K)
        return [logits, probs[:, :n], cand_logits, probs[:, n:]]
