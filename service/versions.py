"""Model versions: the repository's directories, the version policy that picks the ones served,
and the catalog that loads, swaps and retires them without dropping a request.

A request takes the current `Snapshot` (the served versions, and the decode pool that knows their
inputs) when it arrives and holds it until it is answered. A load builds the next snapshot beside
it (each new version verified, warmed up, its batcher started, a decode pool for the new lineup
started) and publishes it in one assignment, so traffic moves at once. A version the new snapshot
leaves out is stopped only when no older snapshot has a holder left: everything it had queued or
in flight has then been answered. A version that fails its checks never enters a snapshot.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vadv2.contract.features import InputError
from vadv2.contract.manifest import Manifest, ManifestError

from .batcher import Batcher
from .decoding import Decoder
from .engine import Engine, ModelDirError, ModelInfo
from .lineup import Lineup
from .settings import Settings

log = logging.getLogger("vadv2.service")

# How long a retired version waits for the requests that hold it (then it is stopped anyway).
RETIRE_TIMEOUT_S = 60.0


def version_dirs(root: Path, name: str) -> dict[str, Path]:
    """The version folders of DIR/<name>/ (decimal names), oldest first."""
    folder = root / name
    if not folder.is_dir():
        return {}
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.isascii() and p.name.isdecimal()]
    return {p.name: p for p in sorted(found, key=lambda p: int(p.name))}


def model_names(root: Path) -> list[str]:
    """The models of a repository: its folders that hold at least one version folder."""
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and version_dirs(root, p.name))


def select(policy: str, versions: list[str]) -> list[str]:
    """The versions a policy serves, of `versions` (oldest first): `all`, `latest:N` or
    `specific:7,8` (Triton's three policies)."""
    if policy == "all":
        return list(versions)
    kind, _, arg = policy.partition(":")
    if kind == "latest":
        return versions[-int(arg) :]
    wanted = {str(int(v)) for v in arg.split(",")}
    return [v for v in versions if str(int(v)) in wanted]


@dataclass
class Served:
    """One loaded version: its engine, its batcher, where it came from and its role."""

    engine: Engine
    batcher: Batcher
    path: Path
    load_seconds: float
    role: str = "serving"  # or "shadow": loaded beside, answering only requests that name it

    @property
    def info(self) -> ModelInfo:
        return self.engine.info

    @property
    def key(self) -> tuple[str, str]:
        return self.info.name, self.info.version


@dataclass
class Snapshot:
    """The versions served at one moment, and the requests holding them."""

    lineup: Lineup
    served: dict[tuple[str, str], Served]
    decoder: Decoder
    shadow: Served | None = None
    holders: int = 0

    def get(self, name: str, version: str) -> Served:
        return self.served[(name, version)]

    def default(self, name: str) -> Served:
        return self.served[(name, self.lineup.defaults[name])]


class Catalog:
    """Loads the versions the settings ask for, publishes them as snapshots, retires the ones
    left out. One change at a time (`lock`); requests never wait for it."""

    def __init__(self, settings: Settings, make_batcher: Callable[[Engine], Batcher], on_change: Callable):
        self.settings = settings
        self.make_batcher = make_batcher
        self.on_change = on_change  # (snapshot) -> None: metrics, after each publish
        self.current: Snapshot | None = None
        self.retired: list[Snapshot] = []
        self.failures: dict[tuple[str, str], str] = {}  # why a version failed its last load
        self.unloaded: set[str] = set()  # models unloaded by a control call, left alone by polls
        self.lock = asyncio.Lock()

    # --------------------------------------------------------------------------- requests

    def acquire(self) -> Snapshot | None:
        snap = self.current
        if snap is not None:
            snap.holders += 1
        return snap

    @staticmethod
    def hold(snap: Snapshot) -> None:
        snap.holders += 1

    @staticmethod
    def release(snap: Snapshot) -> None:
        snap.holders -= 1

    # ---------------------------------------------------------------------------- sources

    def wanted(self, names: list[str] | None = None) -> dict[tuple[str, str], tuple[Path, str]]:
        """(name, version) -> (folder, role) of what the settings serve of `names` (None: every
        model not unloaded): the policy's versions, and the shadow version beside them."""
        s = self.settings
        if s.model_repository is None:
            try:
                manifest = Manifest.load(s.model_dir, verify=False)
            except ManifestError as exc:
                raise ModelDirError(str(exc)) from None
            return {(manifest.name, manifest.version): (s.model_dir, "serving")}
        root = s.model_repository
        names = [n for n in model_names(root) if n not in self.unloaded] if names is None else names
        out = {}
        for name in names:
            dirs = version_dirs(root, name)
            for v in select(s.version_policy, list(dirs)):
                out[(name, v)] = (dirs[v], "serving")
            if s.shadow_version and s.shadow_version in dirs and name == self.plan_model():
                # A shadow, whether or not the policy picks it: it answers only requests naming it.
                out[(name, s.shadow_version)] = (dirs[s.shadow_version], "shadow")
        return out

    def plan_model(self) -> str:
        """The model /plan serves: model_name, else the repository's first."""
        s = self.settings
        if s.model_name or s.model_repository is None:
            return s.model_name or ""
        names = model_names(s.model_repository)
        return names[0] if names else ""

    def _load(self, path: Path, key: tuple[str, str], role: str, engine: Engine | None = None) -> Served:
        """Verifies (manifest, checksums, graphs, parity gate: Engine's checks), loads and warms
        one version and starts its batcher; raises ModelDirError with the reason."""
        start = time.perf_counter()
        engine = engine or Engine.from_settings(self.settings, path)
        info = engine.info
        if (info.name, info.version) != key:
            raise ModelDirError(
                f"{path}: its manifest names {info.name!r} version {info.version!r}, not {key[0]}/{key[1]} "
                "(export a new version with vadv2-export --name and --version, do not copy one)"
            )
        engine.warm_up(self.settings.warmup_runs)
        batcher = self.make_batcher(engine)
        batcher.start()
        return Served(engine, batcher, path, time.perf_counter() - start, role)

    # ---------------------------------------------------------------------------- changes

    async def start(self, preloaded: Engine | None = None) -> None:
        """The first snapshot. A version that fails to load is a ModelDirError here: the server
        does not start without what it was asked to serve."""
        async with self.lock:
            await self._apply(self.wanted(), strict=True, preloaded=preloaded)

    async def reconcile(self) -> list[str]:
        """Serves what the repository and the policy give now (a poll). Returns the reasons of
        the versions that failed to load; the others went ahead."""
        async with self.lock:
            return await self._apply(self.wanted(), strict=False)

    async def load(self, name: str) -> list[str]:
        """A load call: the model read again from the repository by the policy, the other models
        as they are. Versions that fail are left out and the served ones keep serving (`strict`:
        then nothing changes and the reasons are raised as a ModelDirError)."""
        async with self.lock:
            if not version_dirs(self.settings.model_repository, name):
                raise InputError(
                    "model_name",
                    f"the repository has no model {name!r} (no DIR/{name}/<version>/)",
                    404,
                    "not_found",
                )
            self.unloaded.discard(name)
            wanted = {k: (s.path, s.role) for k, s in self._served().items() if k[0] != name}
            return await self._apply(wanted | self.wanted([name]), strict=True)

    async def unload(self, name: str) -> None:
        async with self.lock:
            if not any(k[0] == name for k in self._served()):
                raise InputError("model_name", f"model {name!r} is not loaded", 404, "not_found")
            self.unloaded.add(name)
            await self._apply(
                {k: (s.path, s.role) for k, s in self._served().items() if k[0] != name}, strict=True
            )

    def _served(self) -> dict[tuple[str, str], Served]:
        return dict(self.current.served) if self.current is not None else {}

    async def _apply(
        self, wanted: dict[tuple[str, str], tuple[Path, str]], strict: bool, preloaded: Engine | None = None
    ) -> list[str]:
        old = self.current
        served = {k: s for k, s in self._served().items() if k in wanted}
        added, failed = [], []
        for key, (path, role) in wanted.items():
            if key in served:
                served[key].role = role
                continue
            try:
                loaded = await asyncio.to_thread(self._load, path, key, role, preloaded)
            except ModelDirError as exc:
                self.failures[key] = str(exc)
                failed.append(str(exc))
                log.error("version %s/%s not loaded: %s", *key, exc)
                continue
            self.failures.pop(key, None)
            if old is not None and key[0] in old.lineup.defaults:
                loaded.batcher.seed(old.default(key[0]).batcher)
            served[key] = loaded
            added.append(loaded)
            log.info("loaded %s version %s from %s in %.2f s", *key, path, loaded.load_seconds)
        if failed and strict:
            for s in added:  # never took traffic
                await asyncio.to_thread(s.batcher.drain, 1.0)
            raise ModelDirError("; ".join(failed))
        if old is not None and served.keys() == old.served.keys():
            return failed
        lineup = lineup_of(served, self.plan_model())
        specs = {s.info.signature: s.info for s in served.values()}
        if old is not None and specs.keys() <= old.decoder.specs.keys():
            decoder = old.decoder  # these inputs decode as before: no new pool
        else:
            decoder = Decoder(specs, self.settings)
            await asyncio.to_thread(decoder.warm_up)
        shadow = next((s for s in served.values() if s.role == "shadow"), None)
        snap = Snapshot(lineup, served, decoder, shadow)
        self.current = snap  # traffic moves here
        self.on_change(snap)
        if old is not None:
            self.retired.append(old)
            await self._retire()
        return failed

    async def _retire(self) -> None:
        """Stops what no snapshot serves any more once the older snapshots' requests have been
        answered (their queued and in-flight jobs with them), and closes their decode pools."""
        end = time.monotonic() + RETIRE_TIMEOUT_S
        while any(s.holders for s in self.retired) and time.monotonic() < end:
            await asyncio.sleep(0.005)
        if any(s.holders for s in self.retired):
            log.warning(
                "retiring versions that %d requests still hold after %.0f s",
                sum(s.holders for s in self.retired),
                RETIRE_TIMEOUT_S,
            )
        live = {id(s) for s in self.current.served.values()}
        for snap in self.retired:
            for s in snap.served.values():
                if id(s) not in live and s.batcher.running():
                    await asyncio.to_thread(s.batcher.drain, 5.0)
                    log.info("unloaded %s version %s", *s.key)
            if snap.decoder is not self.current.decoder:
                await asyncio.to_thread(snap.decoder.close)
        self.retired = []

    async def close(self) -> None:
        """Shutdown: every batcher answers what it queued, the decode pools close."""
        snaps = [*self.retired, *([self.current] if self.current else [])]
        for snap in snaps:
            for s in snap.served.values():
                if s.batcher.running():
                    await asyncio.to_thread(s.batcher.drain, 30.0)
            await asyncio.to_thread(snap.decoder.close)


def lineup_of(served: dict[tuple[str, str], Served], plan_model: str) -> Lineup:
    infos: dict[str, dict[str, ModelInfo]] = {}
    for (name, version), s in sorted(served.items(), key=lambda kv: (kv[0][0], int_or_text(kv[0][1]))):
        infos.setdefault(name, {})[version] = s.info
    defaults = {}
    for name, versions in infos.items():
        # The newest version that takes traffic; a shadow answers only requests that name it.
        serving = [v for v in versions if served[(name, v)].role == "serving"] or list(versions)
        defaults[name] = serving[-1]
    names = sorted(infos)
    return Lineup(infos, defaults, plan_model if plan_model in infos else (names[0] if names else ""))


def int_or_text(version: str) -> tuple[int, str]:
    return (int(version), "") if version.isascii() and version.isdecimal() else (-1, version)
