"""The served versions as the request decoders see them: a picklable `Lineup` of each model's
versions' ModelInfo (the decode workers hold a copy), and the version a request names."""

from __future__ import annotations

from dataclasses import dataclass

from vadv2.contract.features import InputError

from .engine import ModelInfo


def same_inputs(a: ModelInfo, b: ModelInfo) -> bool:
    """Whether a request decoded for `a` can run on `b` unchanged (what the shadow needs)."""
    return a.signature == b.signature


@dataclass
class Lineup:
    """What the decoders need of the served versions: for each model's versions (oldest first)
    a ModelInfo with its inputs, the version that answers requests naming none, and the model
    /plan serves. The info of a version is one with its signature, not necessarily its own (the
    decode workers hold one info per signature): a request's version is the key it was picked
    under."""

    infos: dict[str, dict[str, ModelInfo]]  # name -> version -> info
    defaults: dict[str, str]  # name -> the version answering requests without model_version
    plan_model: str

    @classmethod
    def of(cls, info: ModelInfo) -> Lineup:
        """One version alone."""
        return cls({info.name: {info.version: info}}, {info.name: info.version}, info.name)

    def routes(self) -> tuple:
        """This lineup without its infos, each named by its signature (small: sent with every
        decode task)."""
        return (
            {n: {v: i.signature for v, i in vs.items()} for n, vs in self.infos.items()},
            self.defaults,
            self.plan_model,
        )

    @classmethod
    def from_routes(cls, routes: tuple, specs: dict[str, ModelInfo]) -> Lineup:
        by_signature, defaults, plan_model = routes
        infos = {n: {v: specs[sig] for v, sig in vs.items()} for n, vs in by_signature.items()}
        return cls(infos, defaults, plan_model)

    def pick(
        self, name: str | None, version: str | None, field: str = "model_version"
    ) -> tuple[str, str, ModelInfo]:
        """(name, version, info) of the served version a request names (None: the model's
        default), or a 404 InputError."""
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
        version = version or self.defaults[name]
        info = versions.get(version)
        if info is None:
            raise InputError(
                field,
                f"{name} has no served version {version!r}; it serves {list(versions)}",
                404,
                "not_found",
            )
        return name, version, info
