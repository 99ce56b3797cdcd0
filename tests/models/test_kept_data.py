"""The shipped model's training data as the repository keeps it (models/data): every part's
manifest matches its shards byte for byte, `vadv2-train --data` reads the folders as they are,
and the manifest's own command regenerates a shard with the same arrays."""

import hashlib
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from vadv2.models.data.dataset import load_split
from vadv2.models.data.generate import main as generate

DATA = Path(__file__).resolve().parents[2] / "models" / "data"
PARTS = sorted(p.name for p in DATA.iterdir() if (p / "manifest.json").is_file()) if DATA.is_dir() else []


def manifest(part: str) -> dict:
    return json.loads((DATA / part / "manifest.json").read_text())


def test_the_shipped_models_data_is_kept():
    assert "demos" in PARTS


@pytest.mark.parametrize("part", PARTS)
def test_every_shard_is_its_manifests_bytes_and_provenance(part):
    m = manifest(part)
    kept = {name: shard for name, shard in m["shards"].items() if shard["path"]}
    assert kept and {p.name for p in (DATA / part).glob("*.npz")} == set(kept)
    for name, shard in kept.items():
        assert hashlib.sha256((DATA / part / name).read_bytes()).hexdigest() == shard["sha256"], name
    assert m["command"].startswith(f"vadv2-data --out models/data/{part} ")
    # Who drove: no planner (expert, DART), or one whose commit or source is recorded.
    assert m["commit"] and (m["planner_dir"] is None or m["planner_commit"] or m.get("planner_source"))


def test_training_reads_the_kept_folders_as_they_are():
    val = load_split(",".join(str(DATA / p) for p in PARTS), "val")
    assert len(val) == sum(
        s["samples"] for p in PARTS for s in manifest(p)["shards"].values() if s["split"] == "val"
    )
    assert val.frames.shape[1:] == (64, 192) and np.isfinite(val.arrays["trajectory"]).all()


@pytest.mark.slow
def test_the_manifests_command_regenerates_a_shard(tmp_path):
    """The first training shard of the demonstrations, made again with the committed command's
    flags but ten episodes: the expert is deterministic, so the arrays are the committed ones (an
    .npz's bytes are not: the archive stamps its write time)."""
    argv = shlex.split(manifest("demos")["command"])[1:]
    argv[argv.index("--out") + 1] = str(tmp_path)
    for flag, value in (("--train-episodes", "10"), ("--val-episodes", "0"), ("--test-episodes", "0")):
        argv[argv.index(flag) + 1] = value
    assert generate([*argv, "--workers", "1"]) == 0
    with np.load(tmp_path / "train-00000.npz") as made, np.load(DATA / "demos" / "train-00000.npz") as kept:
        assert sorted(made.files) == sorted(kept.files)
        for key in kept.files:
            np.testing.assert_array_equal(made[key], kept[key], err_msg=key)
