"""The one owner of the onnxruntime sessions: loads and checks a model directory, warms up, runs
the encoder and planner graphs on batches. No torch here."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from vadv2.models.features import FeatureSpec

log = logging.getLogger("vadv2.service")


class ModelDirError(ValueError):
    """The model directory is missing files, has wrong checksums, or is not a vadv2 export."""


def sha256_file(path: Path) -> str:
    """The checksum the manifest records for every file (the exporter writes it, we check it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class ModelInfo:
    name: str
    version: str
    checksum: str
    manifest: dict
    vocabulary: np.ndarray  # (N, T, 2) float32
    spec: FeatureSpec
    groups: list[tuple[str, int]]  # (name, default size) in cascade order
    d_model: int
    dt: float


def load_manifest(model_dir: Path) -> ModelInfo:
    """Reads and checks a model directory; every problem is a ModelDirError naming the file."""
    path = model_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ModelDirError(f"{path}: cannot read manifest ({exc})") from None
    if not isinstance(manifest, dict):
        raise ModelDirError(f"{path}: not a vadv2-export manifest (not a JSON object)")
    for key in ("name", "version", "files", "config", "checksum", "scene_groups", "planner", "encoder"):
        if key not in manifest:
            raise ModelDirError(f"{path}: not a vadv2-export manifest (no {key!r})")
    try:
        for key, entry in manifest["files"].items():
            file = model_dir / entry["path"]
            if not file.is_file():
                raise ModelDirError(f"{model_dir}: {key} file {entry['path']} is missing")
            if sha256_file(file) != entry["sha256"]:
                raise ModelDirError(
                    f"{model_dir}: {entry['path']} does not match its manifest checksum (corrupt or replaced)"
                )
        config = manifest["config"]
        vocab_path = model_dir / manifest["files"]["vocabulary"]["path"]
        groups = [(g["name"], int(g["size"])) for g in manifest["scene_groups"]]
        spec = FeatureSpec.from_config(config)
        d_model, dt = int(config["d_model"]), float(config["dt"])
    except ModelDirError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelDirError(
            f"{path}: malformed vadv2-export manifest ({type(exc).__name__}: {exc})"
        ) from None
    try:
        vocabulary = np.load(vocab_path, allow_pickle=False).astype(np.float32)
    except (OSError, ValueError, TypeError) as exc:  # a pickled or truncated file, or not an array
        raise ModelDirError(
            f"{vocab_path}: not a plain numpy array ({str(exc).splitlines()[0][:200]})"
        ) from None
    if vocabulary.ndim != 3 or vocabulary.shape[2] != 2 or not len(vocabulary):
        raise ModelDirError(
            f"{vocab_path}: expected an (N, T, 2) vocabulary, got shape {list(vocabulary.shape)}"
        )
    return ModelInfo(
        name=manifest["name"], version=str(manifest["version"]), checksum=manifest["checksum"], manifest=manifest,
        vocabulary=vocabulary, spec=spec, groups=groups, d_model=d_model, dt=dt,
    )  # fmt: skip


class Engine:
    def __init__(self, model_dir: Path, threads: int, planner_variant: str = "fp32"):
        self.info = load_manifest(model_dir)
        files = self.info.manifest["files"]
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL

        def pick(key: str) -> str:
            # Prefer the offline-optimised graph: it was optimised at export, so start-up skips it.
            return files[f"{key}_optimized"]["path"] if f"{key}_optimized" in files else files[key]["path"]

        planner_key = "planner" if planner_variant == "fp32" else "planner_int8"
        if planner_key not in files:
            raise ModelDirError(
                f"{model_dir}: no {planner_variant} planner in this export (re-export with --int8)"
            )
        try:
            self.planner = ort.InferenceSession(
                str(model_dir / pick(planner_key)), opts, providers=["CPUExecutionProvider"]
            )
            self.encoder = ort.InferenceSession(
                str(model_dir / pick("encoder")), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad graphs
            raise ModelDirError(
                f"{model_dir}: onnxruntime cannot load the graphs ({str(exc).splitlines()[0][:200]})"
            ) from None
        self.encoder_outputs = [o.name for o in self.encoder.get_outputs()]

    def run_planner(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        logits, probs, cand_logits, cand_probs = self.planner.run(None, feeds)
        return {
            "logits": logits,
            "probabilities": probs,
            "candidate_logits": cand_logits,
            "candidate_probabilities": cand_probs,
        }

    def run_encoder(self, images: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.encoder_outputs, self.encoder.run(None, {"images": images}), strict=True))

    def scene_feeds(self, encoded: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {
            f"{g}_{part}": encoded[f"{g}_{part}"] for g, _ in self.info.groups for part in ("tokens", "mask")
        }

    def warm_up(self, runs: int) -> float:
        """Runs both graphs on a blank scene; returns the seconds it took."""
        start = time.perf_counter()
        spec = self.info.spec
        images = np.zeros((1, *spec.image_shape), np.uint8)
        for _ in range(runs):
            feeds = self.scene_feeds(self.run_encoder(images))
            feeds.update(navi=spec.navi(0)[None], ego_state=np.zeros((1, len(spec.ego_state_fields)), np.float32),
                         candidates=np.zeros((1, 0, self.info.vocabulary.shape[1], 2), np.float32))  # fmt: skip
            self.run_planner(feeds)
        return time.perf_counter() - start
