"""Service settings: one pydantic-settings object, from CLI flags and VADV2_* environment
variables, validated at start-up."""

from __future__ import annotations

import difflib
import os
from pathlib import Path

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

VERSION_POLICY = r"^(all|latest:[1-9][0-9]{0,3}|specific:[0-9]{1,9}(,[0-9]{1,9})*)$"


def default_model_dir() -> Path:
    """The shipped default model: the newest version under service/model_repository/vadv2."""
    root = Path(__file__).resolve().parent / "model_repository" / "vadv2"
    versions = sorted(
        (p for p in root.glob("*") if p.is_dir() and p.name.isascii() and p.name.isdigit()),
        key=lambda p: int(p.name),
    )
    return versions[-1] if versions else root / "1"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VADV2_", extra="forbid")

    host: str = Field("127.0.0.1", description="interface to bind")
    port: int = Field(8000, ge=1, le=65535, description="TCP port")
    allow_grpc: bool = Field(True, description="also serve OIP v2 over gRPC (KServe's GRPCInferenceService)")
    grpc_port: int = Field(8001, ge=1, le=65535, description="gRPC port (Triton's)")
    model_dir: Path = Field(
        default_factory=default_model_dir, description="exported model directory (vadv2-export output)"
    )
    model_repository: Path | None = Field(
        None,
        description="serve DIR/<name>/<version>/ folders (vadv2-export --out DIR) by version_policy, instead of model_dir",
    )
    version_policy: str = Field(
        "latest:1",
        pattern=VERSION_POLICY,
        description="versions of each repository model to serve: latest:N, all, or specific:7,8",
    )
    model_name: str | None = Field(
        None, description="the repository model /plan serves (default: the first by name)"
    )
    model_control_mode: str = Field(
        "none",
        pattern="^(none|poll|explicit)$",
        description="none: the versions found at start; poll: rescan the repository every repository_poll_s; "
        "explicit: load and unload through /v2/repository",
    )
    repository_poll_s: float = Field(
        15.0, gt=0, le=86400, description="seconds between repository scans in poll mode"
    )
    control_token: SecretStr | None = Field(
        None,
        description="bearer token the /v2/repository routes require; without one they answer loopback callers only",
    )
    shadow_version: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="a repository version of the /plan model that plans every request off the response path, "
        "for comparison (GET /v2/models/{name}/shadow)",
    )
    max_shadow_queue: int = Field(
        4, ge=1, le=1024, description="shadow requests waiting at once, beyond which new ones are dropped"
    )
    planner_variant: str = Field(
        "auto",
        pattern="^(auto|fp32|int8|int8_rerank)$",
        description="planner graph: fp32, int8, int8_rerank (int8 with its top entries rescored in fp32; both refused unless they passed their parity gate at export), or auto: the fastest that passed, else fp32",
    )
    threads: int = Field(0, ge=0, le=256, description="onnxruntime intra-op threads (0: all cores)")
    execution_provider: str = Field(
        "cpu",
        pattern="^(cpu|cuda|tensorrt)$",
        description="onnxruntime execution provider: cpu, cuda or tensorrt (the GPU ones need the onnxruntime-gpu wheel; auto then serves fp32)",
    )
    # 1, measured: the default planner at batch 8 takes 124 ms per sample against 82 ms at batch 1
    # on 2 cores (B x 4096 x D activations fall out of cache), so on CPU batching costs throughput.
    max_batch_size: int = Field(1, ge=1, le=256, description="largest micro-batch")
    # 0: no waiting; batches form from the requests that queued while the previous batch ran, so a
    # lone request pays no delay and a loaded server still batches (when max_batch_size > 1).
    max_queue_delay_ms: float = Field(
        0.0, ge=0, le=1000, description="how long the batcher waits to fill a batch"
    )
    max_queue_size: int = Field(
        64, ge=1, le=100_000, description="queued requests beyond which new ones get 429"
    )
    deadline_ms: float = Field(
        2000.0, gt=0, le=600_000, description="default per-request deadline (504 when exceeded)"
    )
    # None: the served model's own rule (its manifest's `switching`), chosen with it on val seeds;
    # a value here overrides it for every model the server holds.
    confidence_threshold: float | None = Field(
        None,
        ge=0,
        le=1,
        description="top-1 probability below which the decision is fallback (default: the model's)",
    )
    conflict_threshold: float | None = Field(
        None,
        ge=0,
        le=1,
        description="conflict mass (image requests) above which the decision is fallback; 1: never "
        "(default: the model's)",
    )
    threshold_min: float = Field(0.0, ge=0, le=1, description="lowest threshold a request may ask for")
    threshold_max: float = Field(0.5, ge=0, le=1, description="highest threshold a request may ask for")
    max_top_k: int = Field(64, ge=1, le=4096, description="largest top_k a request may ask for")
    max_candidates: int = Field(
        256, ge=0, le=4096, description="largest number of extra candidate trajectories per request"
    )
    max_body_bytes: int = Field(16 << 20, ge=1024, description="request body size limit")
    # Room for the decode queue's bodies (8 x 16 MB) and as much again being read.
    max_buffered_body_bytes: int = Field(
        256 << 20,
        ge=1024,
        description="request body bytes held at once, all requests together (503 beyond)",
    )
    # Large bodies are decoded (JSON parse, base64, PNG, validation) in worker processes: a thread
    # does not help, json.loads holds the GIL for ~300 ms on a 16 MB nested-list body.
    decode_workers: int = Field(2, ge=1, le=64, description="processes that decode large request bodies")
    inline_decode_bytes: int = Field(
        128 << 10,
        ge=0,
        description="bodies up to this size are decoded in the server process (cheaper than IPC)",
    )
    max_decode_queue: int = Field(
        8,
        ge=1,
        le=1024,
        description="large bodies decoding or waiting to decode, beyond which new ones get 429",
    )
    # 64 KiB: nginx's default allows 4 x 8 KiB header lines; no client of this API needs more.
    max_header_bytes: int = Field(
        64 << 10, ge=1024, le=16 << 20, description="request line and headers size limit (431 beyond)"
    )
    header_timeout_s: float = Field(
        10.0, gt=0, le=600, description="time a client has to send its request headers"
    )
    body_timeout_s: float = Field(
        60.0, gt=0, le=3600, description="time a client has to send its request body"
    )
    keep_alive_s: float = Field(
        5.0, gt=0, le=600, description="idle time after which a keep-alive connection is closed"
    )
    warmup_runs: int = Field(3, ge=0, le=100, description="inference runs before readiness")
    log_level: str = Field("info", pattern="^(debug|info|warning|error)$", description="log level")
    log_format: str = Field(
        "json", pattern="^(json|text)$", description="json: one object per line with request_id; text: plain"
    )

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.confidence_threshold is not None and not (
            self.threshold_min <= self.confidence_threshold <= self.threshold_max
        ):
            raise ValueError(
                f"confidence_threshold={self.confidence_threshold} must lie within [threshold_min, threshold_max] = "
                f"[{self.threshold_min}, {self.threshold_max}]"
            )
        if self.max_buffered_body_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_buffered_body_bytes={self.max_buffered_body_bytes} is below max_body_bytes="
                f"{self.max_body_bytes}: a body the size limit allows could never be read"
            )
        if self.model_repository is not None:
            if "model_dir" in self.model_fields_set:
                raise ValueError("give model_dir or model_repository, not both")
            if not self.model_repository.is_dir():
                raise ValueError(f"model_repository={self.model_repository} is not a directory")
        elif self.model_control_mode != "none" or self.shadow_version:
            raise ValueError(
                "model_control_mode and shadow_version need model_repository: a model_dir is one version"
            )
        elif not (self.model_dir / "manifest.json").is_file():
            raise ValueError(
                f"model_dir={self.model_dir} has no manifest.json: point it at a vadv2-export output directory"
            )
        return self

    @property
    def intra_op_threads(self) -> int:
        return self.threads or (os.cpu_count() or 1)


def unknown_environment(environ=os.environ) -> list[str]:
    """One line per VADV2_* variable that looks like a mistyped setting. pydantic-settings ignores
    unknown ones, so VADV2_THREDS=1 would leave the default in force without a word. Only close
    matches (0.85: VADV2_THREDS, VADV2_NUM_THREADS, VADV2_MAX_BATCH) are named: the project's other
    variables (VADV2_TEST_PORT, VADV2_FUZZ_EXAMPLES, the locustfile's VADV2_PAYLOAD) are not
    settings and may share the server's environment."""
    known = [f"VADV2_{name.upper()}" for name in Settings.model_fields]
    lines = []
    for key in sorted(k for k in environ if k.upper().startswith("VADV2_") and k.upper() not in known):
        close = difflib.get_close_matches(key.upper(), known, n=1, cutoff=0.85)
        if close:
            lines.append(
                f"environment variable {key} is not a vadv2-serve setting and is ignored (did you mean {close[0]}?)"
            )
    return lines
