"""Demonstration shards -> training batches.

A split is loaded whole into memory (frames are small grayscale images) and batches are cut by
vectorised indexing, nanoGPT style, rather than a per-item DataLoader: on 2 cores the Python cost
of per-sample collation would rival the model's.
"""

from __future__ import annotations

import json
import logging
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from vadv2.contract.conflict import MAP_AHEAD, conflict_labels
from vadv2.contract.features import FeatureSpec
from ..vocabulary import best_match
from .generate import SAMPLE_KEYS, file_sha256

log = logging.getLogger(__name__)

CONFLICT_KEYS = ("agent_boxes", "agent_future", "agent_future_valid", "agent_valid", "map_points", "map_classes", "map_valid")
SCENE_TARGET_KEYS = (*CONFLICT_KEYS, "agent_velocity")


@dataclass
class DemoSplit:
    frames: np.ndarray  # (F, H, W) uint8, every frame of every episode in the split
    arrays: dict[str, np.ndarray]  # SAMPLE_KEYS + episode_seed, scene; frame_index indexes `frames`

    def __len__(self) -> int:
        return len(self.arrays["frame_index"])

    def images(self, index: np.ndarray, history: int) -> np.ndarray:
        """(B,) sample indices -> (B, history, H, W) sensor stacks, oldest frame first."""
        offsets = np.arange(-history + 1, 1)
        return self.frames[self.arrays["frame_index"][index][:, None] + offsets]

    def subset(self, index: np.ndarray) -> DemoSplit:
        return DemoSplit(self.frames, {k: v[index] for k, v in self.arrays.items()})

    def check_sensor(self, height: int, width: int, what: str) -> None:
        """A model and data of different sensor sizes (a --tiny one and a full one) are a
        ValueError naming both, not a traceback from the feature builder."""
        if self.frames.shape[1:] != (height, width):
            raise ValueError(
                f"{what} expects {height}x{width} frames, the data holds {self.frames.shape[1]}x"
                f"{self.frames.shape[2]} (data made with vadv2-data --tiny goes with --tiny models)"
            )


def data_folders(data: str | Path) -> list[Path]:
    """`--data` names one vadv2-data folder or several, comma-separated (demonstrations plus
    DAgger / DART recovery rounds are aggregated this way)."""
    return [Path(f) for f in str(data).split(",") if f]


def load_split(data: str | Path, split: str) -> DemoSplit:
    """One split from every folder of `data` that has it, concatenated."""
    frames, arrays, offset = [], {k: [] for k in (*SAMPLE_KEYS, "episode_seed", "scene")}, 0
    for folder in data_folders(data):
        manifest_path = folder / "manifest.json"
        if not manifest_path.exists():
            raise FileNotFoundError(f"{manifest_path} not found: run vadv2-data first")
        try:
            shards = json.loads(manifest_path.read_text())["shards"]
            names = sorted(n for n, s in shards.items() if s["split"] == split and s["path"])
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{manifest_path}: not a vadv2-data manifest ({type(exc).__name__}: {exc})") from None
        for name in names:
            expected = shards[name].get("sha256")
            # A shard truncated or overwritten in a clone trains on whatever it holds otherwise.
            if expected and file_sha256(folder / name) != expected:
                raise ValueError(f"{folder / name}: sha256 differs from {manifest_path}'s; regenerate it with the manifest's command")
            with np.load(folder / name, allow_pickle=False) as shard:
                for k in arrays:
                    arrays[k].append(shard[k] + offset if k == "frame_index" else shard[k])
                frames.append(shard["frames"])
                offset += len(shard["frames"])
    if not frames:
        raise ValueError(f"no {split!r} shards in {data}")
    return DemoSplit(np.concatenate(frames), {k: np.concatenate(v) for k, v in arrays.items()})


def _labels_chunk(
    vocabulary: np.ndarray, arrays: dict[str, np.ndarray], dt: float, headway: tuple[float, ...], brake: float
) -> np.ndarray:
    out = np.empty((len(arrays["agent_boxes"]), len(vocabulary)), dtype=bool)
    for i in range(len(out)):
        sample = (arrays[k][i] for k in CONFLICT_KEYS)
        out[i] = conflict_labels(vocabulary, *sample, reach=MAP_AHEAD, dt=dt, headway=headway, brake=brake)
    return out


def compute_labels(
    split: DemoSplit,
    vocabulary: np.ndarray,
    workers: int = 2,
    dt: float = 0.5,
    headway: tuple[float, ...] = (),
    brake: float = 0.0,
    conflicts: bool = True,
) -> dict[str, np.ndarray]:
    """Best-match index (S,) and conflict labels packed as bits (S, ceil(N/8)) for a split;
    `headway` (seconds) adds closing-too-fast conflicts and `brake` (m/s^2, > 0) ending-too-fast
    ones, at waypoints `dt` apart. Without `conflicts` every bit is 0 (for a loss that reads
    none)."""
    target_index = best_match(split.arrays["trajectory"], vocabulary)
    if not conflicts:
        bits = np.zeros((len(split), -(-len(vocabulary) // 8)), np.uint8)
        return {"target_index": target_index, "conflict_bits": bits}
    chunks = np.array_split(np.arange(len(split)), max(workers * 8, 1))
    jobs = [{k: split.arrays[k][c] for k in CONFLICT_KEYS} for c in chunks if len(c)]
    label = partial(_labels_chunk, vocabulary, dt=dt, headway=headway, brake=brake)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            parts = list(pool.map(label, jobs))
    else:
        parts = [label(j) for j in jobs]
    return {"target_index": target_index, "conflict_bits": np.packbits(np.concatenate(parts), axis=1)}


class BatchMaker:
    """Cuts torch batches from a split; the feature builder checks and encodes the inputs exactly
    as the service does."""

    def __init__(self, split: DemoSplit, labels: dict[str, np.ndarray], spec: FeatureSpec, vocab_size: int):
        self.split, self.labels, self.spec, self.vocab_size = split, labels, spec, vocab_size

    def __call__(self, index: np.ndarray) -> dict:
        import torch

        a = self.split.arrays
        features = self.spec.build_batch(self.split.images(index, self.spec.image_history), a["navi"][index], a["ego_state"][index])
        batch = {k: torch.from_numpy(v) for k, v in features.items()}
        conflict = np.unpackbits(self.labels["conflict_bits"][index], axis=1, count=self.vocab_size).astype(bool)
        batch.update(
            target_index=torch.from_numpy(self.labels["target_index"][index]),
            target_trajectory=torch.from_numpy(a["trajectory"][index]),
            conflict=torch.from_numpy(conflict),
        )
        for k in SCENE_TARGET_KEYS:
            batch[k] = torch.from_numpy(a[k][index])
        return batch
