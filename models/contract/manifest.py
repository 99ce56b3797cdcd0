"""The model directory's contract: `manifest.json`, written by `vadv2-export`, read by the service,
the benchmarks and evaluation. Every reader goes through `Manifest`; no one reads its keys.

Each fact is stored once: navigation classes, ego-state fields, scene groups, dt and sizes live in
`config` (the model's own `VADv2Config`); the graphs' tensor specs in `planner` / `encoder`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    InstanceOf,
    PlainSerializer,
    ValidationError,
    field_validator,
    model_validator,
)

from .config import VADv2Config
from .post_solver import missing_state_fields, tolerance_problem

# 2: each fact once (schema 1 also kept navi classes, ego fields and scene groups at the top level).
MANIFEST_SCHEMA = 2


class ManifestError(ValueError):
    """A model directory that is not a readable vadv2 export; the message names the file."""


def sha256_file(path: Path) -> str:
    """The checksum the manifest records for every file (the exporter writes it, readers check it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TensorSpec(_Strict):
    """One graph input or output. A string dimension is dynamic (B: batch, M_<group>: tokens)."""

    name: str
    shape: list[int | str]
    dtype: Literal["float32", "bool", "uint8"]
    units: str | None = None
    default_size: int | None = None  # scene-token inputs: the encoder's token count


class GraphSpec(_Strict):
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]


def _inside(path: str) -> str:
    # A model directory is copied, mounted and versioned as one folder: a file entry that reaches
    # outside it (/x, ../x) would serve whatever lies there once its checksum was redone.
    parts = PurePosixPath(path).parts
    if not parts or PurePosixPath(path).is_absolute() or ".." in parts or "\\" in path:
        raise ValueError(f"must be a relative path inside the model directory, got {path!r}")
    return path


class FileEntry(_Strict):
    path: Annotated[str, AfterValidator(_inside)]
    sha256: str
    bytes: int


class SourceCheckpoint(_Strict):
    path: str
    sha256: str
    provenance: dict[
        str, Any
    ]  # training provenance (data, seed, metrics, calibration), as written by training


def _config(value: Any) -> VADv2Config:
    return value if isinstance(value, VADv2Config) else VADv2Config.from_dict(value)


ModelConfig = Annotated[
    InstanceOf[VADv2Config],
    BeforeValidator(_config),
    PlainSerializer(lambda c: c.to_dict(), return_type=dict),
]
# The files of an export: the three every export has, and the variants (the quantised planners,
# *_optimized).
FileKey = Literal[
    "planner",
    "encoder",
    "vocabulary",
    "planner_int8",
    "planner_int8_rerank",
    "planner_optimized",
    "encoder_optimized",
    "planner_int8_optimized",
    "planner_int8_rerank_optimized",
]


# A faster planner graph may be served only where it chooses like fp32 (the parity targets, on
# validation scenes): the trajectory it ranks first keeps >= 0.95x fp32's top-1 probability in
# >= 99.5 % of scenes (a swap inside a near-tie is allowed), |delta top-1 probability| p99 <= 0.01,
# and at most 0.5 % of learned/fallback decisions flip at the switching threshold.
# The switching threshold of an export that names none (`vadv2-export --threshold`). It was chosen
# for the round-5 model on closed-loop validation seeds after calibration: on 28 val episodes of
# traffic denser than any in training (density 2.5) switching collided in 7 / 5 / 4 / 3 / 2 of them
# at 0.08 / 0.11 / 0.14 / 0.17 / 0.2, and fewest collisions within a 20 % fallback budget gives 0.2.
DEFAULT_CONFIDENCE_THRESHOLD = 0.2
NEAR_TIE = 0.95
# The quantised planner variants, fastest first: `auto` serves the first that passed its gate.
QUANTISED_VARIANTS = ("int8", "int8_rerank")


def planner_key(variant: str) -> str:
    """The FileKey of a planner variant's graph: planner for fp32, planner_<variant> otherwise."""
    return "planner" if variant == "fp32" else f"planner_{variant}"


GATE = {
    "near_tie_agreement": (">=", 0.995),
    "delta_top1_probability_p99": ("<=", 0.01),
    "decision_flips": ("<=", 0.005),
    "conflict_decision_flips": ("<=", 0.005),
}


class Switching(_Strict):
    """When the service hands a plan to the fallback planner unless the server or the request says
    otherwise. A rule belongs to a model: confidences move with every model and temperature, so it
    is chosen with the model on closed-loop val seeds and exported with it."""

    confidence_threshold: float = Field(
        DEFAULT_CONFIDENCE_THRESHOLD, ge=0, le=1, description="top-1 probability below which it falls back"
    )
    conflict_threshold: float = Field(
        1.0, ge=0, le=1, description="conflict mass (image requests) above which it falls back; 1: never"
    )


class PostSolver(_Strict):
    """How the service refines the top-1 where a request names no refine_tolerance. Like the
    switching rule it belongs to a model: chosen with it on closed-loop val seeds, exported with it."""

    refine_tolerance: float = Field(
        0.0, description="m: the post-solver's tolerance for every plan; 0: refine only when a request asks"
    )

    @field_validator("refine_tolerance")
    @classmethod
    def _tolerance(cls, v: float) -> float:
        if problem := tolerance_problem(v):
            raise ValueError(problem)
        return v


class PlannerParity(_Strict):
    """A planner graph against PyTorch on the same scene tokens."""

    samples: int
    max_abs_logit_diff: float
    candidate_max_abs_logit_diff: float
    top1_agreement: float
    near_tie_agreement: float = Field(
        description=f"its top-1 has fp32 probability >= {NEAR_TIE} x fp32's top-1"
    )
    top10_overlap_mean: float
    top10_overlap_min: int
    delta_top1_probability_p50: float
    delta_top1_probability_p99: float
    decision_flips: float = Field(description="fraction of learned/fallback decisions flipped at `threshold`")
    threshold: float
    # The conflict rule's decisions (image inputs, the PyTorch encoder's perception for both): the
    # mass moves with every probability, so a graph that keeps the top-1 may still flip them.
    # None in manifests written before it was measured.
    conflict_decision_flips: float | None = Field(
        None, description="fraction of learned/fallback decisions flipped at `conflict_threshold`"
    )
    delta_conflict_mass_p99: float | None = None
    conflict_threshold: float | None = None
    forced: bool = False  # written with --force although it fails the gate

    def gate_failures(self) -> list[str]:
        """The gate's checks this graph fails, each as 'name value (needs op bound)'."""
        out = []
        for name, (op, bound) in GATE.items():
            value = getattr(self, name)
            if value is None:  # not measured by the exporter that wrote it
                continue
            if not (value >= bound if op == ">=" else value <= bound):
                out.append(f"{name} {value:.4g} (needs {op} {bound})")
        return out


class EncoderParity(_Strict):
    samples: int
    max_abs_diff: dict[str, float]


class Parity(_Strict):
    source: str  # "validation samples" or "seeded random scenes"
    encoder: EncoderParity
    planner_fp32: PlannerParity
    # Variants measured at export; a variant that failed the gate (and was not forced) is recorded
    # here but has no file.
    planner_int8: PlannerParity | None = None
    planner_int8_rerank: PlannerParity | None = None
    rerank_k: int | None = None  # vocabulary entries the int8_rerank planner rescores in fp32


class Manifest(_Strict):
    manifest_schema: Literal[2] = MANIFEST_SCHEMA
    name: str
    version: str
    created: str
    checksum: str = Field(
        description="sha256 over the files' checksums: what the service reports with every plan"
    )
    source_checkpoint: SourceCheckpoint
    config: ModelConfig
    frame: str = "ego frame: x forward, y left, metres"
    planner: GraphSpec
    encoder: GraphSpec
    files: dict[FileKey, FileEntry]
    opset: int
    versions: dict[str, str]
    parity: Parity
    switching: Switching = Switching()  # an export from before the rule was recorded: the old default
    post_solver: PostSolver = PostSolver()  # an export from before it was recorded: refine when asked

    @model_validator(mode="after")
    def _refinable(self) -> Manifest:
        if self.post_solver.refine_tolerance > 0 and (
            reason := missing_state_fields(self.config.ego_state_fields)
        ):
            raise ValueError(f"post_solver: {reason}")
        return self

    def variant_problem(self, variant: str) -> str | None:
        """Why the planner `variant` may not be served from this export (None: it may)."""
        if variant == "fp32":
            return None
        figures = getattr(self.parity, f"planner_{variant}", None)
        if figures is None:
            return f"no {variant} planner in this export"
        failures = figures.gate_failures()
        if failures:
            return f"the {variant} planner fails the parity gate ({'; '.join(failures)}, on {figures.samples} {self.parity.source})"
        if planner_key(variant) not in self.files:
            return f"no {variant} planner file in this export"
        return None

    @staticmethod
    def combined_checksum(files: dict[str, FileEntry]) -> str:
        return hashlib.sha256("".join(f.sha256 for f in files.values()).encode()).hexdigest()

    def path_of(self, key: str, optimized: bool = True) -> str:
        """A file's path; the offline-optimised graph when there is one (start-up then skips it)."""
        if optimized and f"{key}_optimized" in self.files:
            return self.files[f"{key}_optimized"].path
        if key not in self.files:
            raise ManifestError(f"this export has no {key} file")
        return self.files[key].path

    def write(self, model_dir: Path) -> Path:
        path = Path(model_dir) / "manifest.json"
        path.write_text(json.dumps(self.model_dump(mode="json"), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, model_dir: Path, verify: bool = True) -> Manifest:
        """Reads model_dir/manifest.json and (with verify) checks every file against its checksum.
        Every problem is one ManifestError line naming the file."""
        path = Path(model_dir) / "manifest.json"
        try:
            raw = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise ManifestError(f"{path}: cannot read manifest ({exc})") from None
        if not isinstance(raw, dict):
            raise ManifestError(f"{path}: not a vadv2-export manifest (not a JSON object)")
        schema = raw.get("manifest_schema")
        if schema != MANIFEST_SCHEMA:
            raise ManifestError(
                f"{path}: manifest schema {schema!r}, this code reads schema {MANIFEST_SCHEMA} "
                "(re-export the checkpoint with this version's vadv2-export)"
            )
        try:
            manifest = cls.model_validate(raw)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "manifest"
            raise ManifestError(
                f"{path}: malformed vadv2-export manifest at {where}: {first['msg']}"
            ) from None
        except (TypeError, ValueError, KeyError) as exc:  # VADv2Config's own checks
            raise ManifestError(f"{path}: malformed vadv2-export manifest ({exc})") from None
        if verify:
            for key, entry in manifest.files.items():
                file = Path(model_dir) / entry.path
                if not file.is_file():
                    raise ManifestError(f"{model_dir}: {key} file {entry.path} is missing")
                if sha256_file(file) != entry.sha256:
                    raise ManifestError(
                        f"{model_dir}: {entry.path} does not match its manifest checksum (corrupt or replaced)"
                    )
            # The model's identity in every response: it must be the files' combined checksum.
            if manifest.checksum != cls.combined_checksum(manifest.files):
                raise ManifestError(
                    f"{path}: checksum {manifest.checksum[:12]}... is not the combined checksum of its files"
                )
        return manifest
