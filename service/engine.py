"""The one owner of the onnxruntime sessions: loads and checks a model directory, warms up, runs
the encoder and planner graphs on batches. No torch here."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from vadv2.contract.features import FeatureSpec
from vadv2.contract.manifest import QUANTISED_VARIANTS, Manifest, ManifestError, planner_key
from vadv2.contract.sessions import ProviderUnavailable, ort_session

from .settings import Settings

log = logging.getLogger("vadv2.service")


class ModelDirError(ValueError):
    """The model directory is missing files, has wrong checksums, or is not a vadv2 export."""


@dataclass
class ModelInfo:
    manifest: Manifest
    vocabulary: np.ndarray  # (N, T, 2) float32
    spec: FeatureSpec
    groups: list[tuple[str, int]]  # (name, default size) in cascade order

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def checksum(self) -> str:
        return self.manifest.checksum

    @property
    def d_model(self) -> int:
        return self.manifest.config.d_model

    @property
    def dt(self) -> float:
        return self.manifest.config.dt

    @cached_property
    def signature(self) -> str:
        """What decoding a request for this version depends on: versions with one signature take
        the same requests, so one decode pool serves them all (a swap between such versions
        starts none). Cached: the shadow compares it per request, the decode routes per task."""
        return repr((self.groups, self.d_model, self.vocabulary.shape[1:], self.dt, self.spec))

    @cached_property
    def steps(self) -> list[float]:
        """Each waypoint's time from now, seconds."""
        return [(i + 1) * self.dt for i in range(self.vocabulary.shape[1])]


def load_manifest(model_dir: Path) -> ModelInfo:
    """Reads and checks a model directory; every problem is a ModelDirError naming the file."""
    try:
        manifest = Manifest.load(model_dir)
    except ManifestError as exc:
        raise ModelDirError(str(exc)) from None
    config = manifest.config
    vocab_path = model_dir / manifest.path_of("vocabulary")
    try:
        vocabulary = np.load(vocab_path, allow_pickle=False).astype(np.float32)
    except (OSError, ValueError, TypeError) as exc:  # a pickled or truncated file, or not an array
        raise ModelDirError(
            f"{vocab_path}: not a plain numpy array ({str(exc).splitlines()[0][:200]})"
        ) from None
    expected = (config.vocab_size, config.num_waypoints, 2)
    if vocabulary.shape != expected:
        raise ModelDirError(
            f"{vocab_path}: expected a {list(expected)} vocabulary, got shape {list(vocabulary.shape)}"
        )
    if not np.isfinite(vocabulary).all():
        raise ModelDirError(f"{vocab_path}: the vocabulary holds NaN or Inf")
    groups = [(g.name, g.size) for g in config.active_groups]
    return ModelInfo(
        manifest=manifest, vocabulary=vocabulary, spec=FeatureSpec.from_config(config), groups=groups
    )


class Engine:
    def __init__(
        self,
        model_dir: Path,
        threads: int,
        planner_variant: str = "fp32",
        max_batch_size: int = 1,
        provider: str = "cpu",
    ):
        self.info = load_manifest(model_dir)
        manifest = self.info.manifest
        # Dynamic int8 quantises activations with one scale per batch tensor, so a request's scores
        # would move with its batch neighbours and its padding: the gate measured it alone.
        batched = max_batch_size > 1
        if planner_variant == "auto":  # the fastest graph that passed its parity gate, else fp32
            passed = [v for v in QUANTISED_VARIANTS if manifest.variant_problem(v) is None]
            # The int8 graphs are a CPU speed-up: the GPU providers lack their dynamic-quantisation
            # kernels and would run those nodes on the CPU.
            planner_variant = passed[0] if passed and not batched and provider == "cpu" else "fp32"
        if planner_variant != "fp32" and batched:
            raise ModelDirError(
                f"{model_dir}: the {planner_variant} planner's scores depend on the rest of its batch; "
                f"serve it with max_batch_size 1 (got {max_batch_size}) or serve fp32"
            )
        problem = manifest.variant_problem(planner_variant)
        if problem:
            raise ModelDirError(f"{model_dir}: {problem}; serve --planner-variant fp32")
        self.planner_variant, self.provider = planner_variant, provider
        try:
            self.planner = ort_session(
                model_dir / manifest.path_of(planner_key(planner_variant)), threads, provider
            )
            self.encoder = ort_session(model_dir / manifest.path_of("encoder"), threads, provider)
        except ProviderUnavailable as exc:
            raise ModelDirError(f"execution provider {provider}: {exc}") from None
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad graphs
            raise ModelDirError(
                f"{model_dir}: onnxruntime cannot load the graphs ({str(exc).splitlines()[0][:200]})"
            ) from None
        # A graph swapped for another (the checksums redone) would load and fail per request.
        for key, session, spec in (
            (planner_key(planner_variant), self.planner, manifest.planner),
            ("encoder", self.encoder, manifest.encoder),
        ):
            for side, got, want in (
                ("inputs", session.get_inputs(), spec.inputs),
                ("outputs", session.get_outputs(), spec.outputs),
            ):
                if [t.name for t in got] != [t.name for t in want]:
                    raise ModelDirError(
                        f"{model_dir}: the {key} graph's {side} {[t.name for t in got]} are not the "
                        f"manifest's {[t.name for t in want]}"
                    )
        self.encoder_outputs = [o.name for o in self.encoder.get_outputs()]

    @classmethod
    def from_settings(cls, settings: Settings, model_dir: Path | None = None) -> Engine:
        return cls(
            model_dir or settings.model_dir,
            settings.intra_op_threads,
            settings.planner_variant,
            settings.max_batch_size,
            settings.execution_provider,
        )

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

    def blank_feeds(self) -> dict[str, np.ndarray]:
        """Planner feeds for one blank scene (the encoder runs on black frames): follow_lane, ego
        at rest, no candidates."""
        spec = self.info.spec
        feeds = self.scene_feeds(self.run_encoder(np.zeros((1, *spec.image_shape), np.uint8)))
        feeds.update(
            navi=spec.navi(0)[None],
            ego_state=np.zeros((1, len(spec.ego_state_fields)), np.float32),
            candidates=np.zeros((1, 0, self.info.vocabulary.shape[1], 2), np.float32),
        )
        return feeds

    def warm_up(self, runs: int) -> float:
        """Runs both graphs on a blank scene; returns the seconds it took."""
        start = time.perf_counter()
        for _ in range(runs):
            self.run_planner(self.blank_feeds())
        return time.perf_counter() - start
