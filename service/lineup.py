"""The served versions as the request decoders see them: a picklable `Lineup` of each model's
versions' ModelInfo (the decode workers hold a copy), and the version a request names."""

from __future__ import annotations

from dataclasses import dataclass

from vadv2.contract.features import InputError

from .engine import ModelInfo


def same_inputs(a: ModelInfo, b: ModelInfo) -> bool:
    """Whether a request decoded for `a` can run on `b` unchanged (what the shadow needs)."""
    return (
        a.groups == b.groups
        and a.d_model == b.d_model
        and a.vocabulary.shape[1:] == b.vocabulary.shape[1:]
        and a.dt == b.dt
        and a.spec == b.spec
    )


@dataclass
class Lineup:
    """What the decoders need of the served versions (picklable: the decode workers get a copy):
    each model's versions' ModelInfo, the version that answers requests naming none, and the model
    /plan serves."""

    infos: dict[str, dict[str, ModelInfo]]  # name -> version -> info, oldest version first
    defaults: dict[str, str]  # name -> the version answering requests without model_version
    plan_model: str

    @classmethod
    def of(cls, info: ModelInfo) -> Lineup:
        """One version alone."""
        return cls({info.name: {info.version: info}}, {info.name: info.version}, info.name)

    def pick(self, name: str | None, version: str | None, field: str = "model_version") -> ModelInfo:
        """The served version a request names (None: the model's default), or a 404 InputError."""
        if not self.infos:
            raise InputError(
                None, "no model is loaded (POST /v2/repository/models/{name}/load)", 503, "not_ready"
            )
        name = self.plan_model if name is None else name
        versions = self.infos.get(name)
        if not versions:
            raise InputError(
                "model_name",
                f"unknown model {name!r}; this server serves {sorted(self.infos)}",
                404,
                "not_found",
            )
        if not version:
            return versions[self.defaults[name]]
        info = versions.get(version)
        if info is None:
            raise InputError(
                field,
                f"{name} has no served version {version!r}; it serves {list(versions)}",
                404,
                "not_found",
            )
        return info
