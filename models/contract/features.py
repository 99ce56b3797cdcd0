"""The one feature builder: raw observations -> model inputs, for training and serving alike.

numpy only (the service imports it without torch). Inputs:
    images     (history, H, W) uint8: the sensor stack, oldest frame first (see data/highway.py)
    navi       a navigation class name or index (config.navi_classes)
    ego_state  a mapping field -> value in SI units, or a vector in config.ego_state_fields order
Outputs (`build_batch`): images (B, history, H, W) uint8, navi (B, C) float32
one-hot, ego_state (B, E) float32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


class InputError(ValueError):
    """Bad model input: the one field error every decoder raises, from the feature spec to the
    service's parsers. `field` names the input (None: the whole body); `status` and `type_` are the
    error envelope's (422 validation_error unless a limit says 413 and the like)."""

    def __init__(self, field: str | None, message: str, status: int = 422, type_: str = "validation_error"):
        super().__init__(f"{field}: {message}" if field else message)
        self.field, self.message, self.status, self.type = field, message, status, type_

    def __reduce__(self):  # picklable with all its arguments: decoding runs in worker processes
        return type(self), (self.field, self.message, self.status, self.type)


@dataclass(frozen=True)
class FeatureSpec:
    image_history: int
    image_height: int
    image_width: int
    navi_classes: tuple[str, ...]
    ego_state_fields: tuple[str, ...]

    @classmethod
    def from_config(cls, config) -> FeatureSpec:
        """From a VADv2Config or its dict form (as stored in an export manifest)."""
        get = config.get if isinstance(config, Mapping) else lambda k: getattr(config, k)
        return cls(
            int(get("image_history")),
            int(get("image_height")),
            int(get("image_width")),
            tuple(get("navi_classes")),
            tuple(get("ego_state_fields")),
        )

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.image_history, self.image_height, self.image_width)

    def images(self, images: np.ndarray, field: str = "images") -> np.ndarray:
        arr = np.asarray(images)
        if arr.dtype != np.uint8:
            raise InputError(field, f"expected dtype uint8, got {arr.dtype}")
        if arr.shape != self.image_shape:
            raise InputError(
                field,
                f"expected shape {list(self.image_shape)} (history, height, width), got {list(arr.shape)}",
            )
        return arr

    def navi(self, navi: str | int, field: str = "navi") -> np.ndarray:
        """A class name or index -> (C,) float32 one-hot."""
        if isinstance(navi, str):
            if navi not in self.navi_classes:
                raise InputError(
                    field, f"unknown navigation command {navi!r}; expected one of {list(self.navi_classes)}"
                )
            index = self.navi_classes.index(navi)
        elif isinstance(navi, (int, np.integer)) and not isinstance(navi, bool):
            if not 0 <= int(navi) < len(self.navi_classes):
                raise InputError(
                    field, f"navigation index {navi} out of range 0..{len(self.navi_classes) - 1}"
                )
            index = int(navi)
        else:
            raise InputError(field, f"expected a class name or index, got {type(navi).__name__}")
        one_hot = np.zeros(len(self.navi_classes), np.float32)
        one_hot[index] = 1.0
        return one_hot

    def ego_state(
        self, ego: Mapping[str, float] | Sequence[float] | np.ndarray, field: str = "ego_state"
    ) -> np.ndarray:
        """Named fields (all required, no extras) or a vector in field order -> (E,) float32."""
        if isinstance(ego, Mapping):
            missing = [f for f in self.ego_state_fields if f not in ego]
            extra = [k for k in ego if k not in self.ego_state_fields]
            if missing or extra:
                raise InputError(
                    field,
                    f"expected fields {list(self.ego_state_fields)}; missing {missing}, unknown {extra}",
                )
            values = [ego[f] for f in self.ego_state_fields]
        else:
            values = ego
        try:
            vec = np.asarray(values, dtype=np.float32)
        except (TypeError, ValueError):
            raise InputError(field, "expected numbers") from None
        if vec.shape != (len(self.ego_state_fields),):
            raise InputError(
                field,
                f"expected {len(self.ego_state_fields)} values {list(self.ego_state_fields)}, got shape {list(vec.shape)}",
            )
        if not np.isfinite(vec).all():
            raise InputError(field, "contains NaN or Inf")
        return vec

    def build_batch(
        self, images: np.ndarray, navi: np.ndarray, ego_state: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Batched form of `build`: images (B, history, H, W) uint8, navi (B,) class indices,
        ego_state (B, E) -> the model's batched inputs."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.shape[1:] != self.image_shape:
            raise InputError(
                "images",
                f"expected uint8 (B, {', '.join(map(str, self.image_shape))}), got {images.dtype} {list(images.shape)}",
            )
        navi = np.asarray(navi)
        if (
            navi.shape != images.shape[:1]
            or navi.dtype.kind not in "iu"
            or navi.min() < 0
            or navi.max() >= len(self.navi_classes)
        ):
            raise InputError("navi", f"expected (B,) class indices in 0..{len(self.navi_classes) - 1}")
        ego = np.asarray(ego_state, dtype=np.float32)
        if ego.shape != (len(images), len(self.ego_state_fields)) or not np.isfinite(ego).all():
            raise InputError(
                "ego_state",
                f"expected finite (B, {len(self.ego_state_fields)}) values {list(self.ego_state_fields)}",
            )
        one_hot = np.eye(len(self.navi_classes), dtype=np.float32)[navi]
        return {"images": images, "navi": one_hot, "ego_state": ego}
