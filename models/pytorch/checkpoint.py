"""The checkpoint format: one file, loadable without executing pickled code.

A checkpoint is a `torch.save`d dict holding only tensors and plain strings/ints, so it loads with
`torch.load(weights_only=True)`:

    schema_version  int      CHECKPOINT_SCHEMA (bumped on any incompatible change)
    format          str      "vadv2-checkpoint"
    config          str      JSON of VADv2Config.to_dict()
    vocabulary      tensor   (N, T, 2) float32, ego frame, metres
    state_dict      dict     parameter name -> tensor
    provenance      str      JSON: data (manifest, seeds), training seed, metrics, code version
    tensors_sha256  str      sha256 of the vocabulary and every state_dict tensor (names, dtypes,
                             shapes, bytes): torch does not check its zip's CRCs, so a checkpoint
                             damaged inside a tensor would otherwise load. Checkpoints written
                             before it existed (the shipped round-5 ones) load without the check.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import subprocess
import zipfile
from pathlib import Path

import torch

from vadv2.contract.config import VADv2Config

from .model import VADv2

CHECKPOINT_SCHEMA = 1
CHECKPOINT_FORMAT = "vadv2-checkpoint"


class CheckpointError(ValueError):
    """A file that is not a loadable VADv2 checkpoint; the message says why in one line."""


def code_version() -> str:
    """The git commit of the code (with '+dirty' when the tree has changes), else 'unknown'."""
    try:
        root = Path(__file__).resolve().parent
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def tensors_sha256(vocabulary: torch.Tensor, state_dict: dict[str, torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for name, tensor in [("vocabulary", vocabulary), *sorted(state_dict.items())]:
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        flat = tensor.detach().cpu().contiguous().reshape(-1)  # 1-d: scalars view as bytes too
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: str | Path, model: VADv2, provenance: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "schema_version": CHECKPOINT_SCHEMA,
        "format": CHECKPOINT_FORMAT,
        "config": json.dumps(model.config.to_dict()),
        "vocabulary": model.vocabulary.detach().cpu().clone(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "provenance": json.dumps({"code_version": code_version(), **(provenance or {})}),
    }
    payload["tensors_sha256"] = tensors_sha256(payload["vocabulary"], payload["state_dict"])
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # atomic: a crash mid-save never leaves a truncated checkpoint behind
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The raw payload, validated, with config and provenance parsed. Raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        # torch.save writes a zip archive; anything else (a bare pickle, junk) is not ours.
        raise CheckpointError(f"{path}: not a readable checkpoint (not a torch.save zip archive)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        detail = next((line.strip() for line in str(exc).splitlines() if "Unsupported" in line), "")
        raise CheckpointError(
            f"{path}: refused: the file holds pickled objects or code that weights-only loading does not allow "
            f"({detail[:160]})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({str(exc).splitlines()[0][:160]})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a VADv2 checkpoint (missing format tag {CHECKPOINT_FORMAT!r})")
    version = payload.get("schema_version")
    if version != CHECKPOINT_SCHEMA:
        raise CheckpointError(
            f"{path}: checkpoint schema version {version}, this code reads version {CHECKPOINT_SCHEMA}"
        )
    if "tensors_sha256" in payload:
        try:
            intact = payload["tensors_sha256"] == tensors_sha256(payload["vocabulary"], payload["state_dict"])
        except (KeyError, TypeError, AttributeError, RuntimeError):
            intact = False
        if not intact:
            raise CheckpointError(
                f"{path}: the weights do not match the checkpoint's checksum (corrupt or altered)"
            )
    try:
        payload["config"] = VADv2Config.from_dict(json.loads(payload["config"]))
        payload["provenance"] = json.loads(payload.get("provenance", "{}"))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid config in checkpoint ({exc})") from None
    return payload


def load_checkpoint(path: str | Path, planner: str | None = None) -> tuple[VADv2, dict]:
    """A model in eval mode with the checkpoint's weights, and its provenance. With `planner`, a
    checkpoint of the other planner is a CheckpointError (a probabilistic one passed as the
    deterministic baseline was driven and reported as the baseline)."""
    payload = read_checkpoint(path)
    if planner is not None and payload["config"].planner != planner:
        raise CheckpointError(f"{path} is a {payload['config'].planner} checkpoint; expected a {planner} one")
    try:
        model = VADv2(payload["config"], payload["vocabulary"])
        model.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as exc:  # malformed fields too
        raise CheckpointError(
            f"{path}: weights do not match the stored config ({str(exc).splitlines()[0][:160]})"
        ) from None
    return model.eval(), payload["provenance"]
