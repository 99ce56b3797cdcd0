import json

import numpy as np

from vadv2.models.data.dataset import load_split
from vadv2.models.data.generate import SPLIT_SEED_BASE


def test_shards_hold_real_driving(tiny_data, tiny):
    manifest = json.loads((tiny_data / "manifest.json").read_text())
    assert {s["split"] for s in manifest["shards"].values()} == {"train", "val", "test"}
    train = load_split(tiny_data, "train")
    a = train.arrays
    assert train.frames.shape[1:] == (tiny.image_height, tiny.image_width) and train.frames.dtype == np.uint8
    # The sensor shows something: lane markings and vehicles, not a blank frame.
    assert train.frames.std(axis=(1, 2)).min() > 5
    traj = a["trajectory"]
    assert traj.shape[1:] == (tiny.num_waypoints, 2)
    # Expert drives forward at highway speed: x grows along the trajectory, 3 s covers tens of metres.
    assert (np.diff(traj[..., 0], axis=1) > 0).all() and np.median(traj[:, -1, 0]) > 30
    assert np.isfinite(a["ego_state"]).all() and (a["ego_state"][:, 0] > 5).all()
    assert a["map_valid"].any(axis=1).all()  # every sample sees lanes
    assert a["agent_valid"].any()


def test_splits_use_disjoint_seeds(tiny_data):
    seeds = {
        s: set(load_split(tiny_data, s).arrays["episode_seed"].tolist()) for s in ("train", "val", "test")
    }
    assert (
        not seeds["train"] & seeds["test"]
        and not seeds["train"] & seeds["val"]
        and not seeds["val"] & seeds["test"]
    )
    assert min(seeds["test"]) >= SPLIT_SEED_BASE["test"]


def test_generation_is_deterministic(tiny_data, tmp_path):
    from vadv2.models.data.generate import main as generate

    generate(
        [
            "--out",
            str(tmp_path),
            "--tiny",
            "--train-episodes",
            "1",
            "--val-episodes",
            "0",
            "--test-episodes",
            "0",
            "--duration",
            "15",
            "--workers",
            "1",
            "--scenes",
            "highway-2lane,merge",
        ]
    )
    again = np.load(tmp_path / "train-00000.npz")
    first = np.load(tiny_data / "train-00000.npz")
    n = len(again["frame_index"])
    np.testing.assert_array_equal(again["trajectory"], first["trajectory"][:n])
    np.testing.assert_array_equal(again["frames"], first["frames"][: len(again["frames"])])


def test_every_environment_stops_at_duration(tmp_path):
    """merge-v0 ignores highway-env's `duration` (no step cap): its expert episodes ran to the end
    of the road (16.5 s of frames) whatever --duration said."""
    from vadv2.models.data.generate import main as generate

    out = tmp_path / "merge"
    argv = ["--out", str(out), "--tiny", "--scenes", "merge", "--duration", "5", "--workers", "1"]
    assert generate([*argv, "--train-episodes", "1", "--val-episodes", "0", "--test-episodes", "0"]) == 0
    with np.load(out / "train-00000.npz") as shard:
        assert len(shard["frames"]) == 10  # 5 s at 2 Hz
