import json
import shutil

import numpy as np

from vadv2.evaluation.data import main as generate
from vadv2.models.data.dataset import load_split
from vadv2.models.data.generate import SPLIT_SEED_BASE


def test_a_dagger_round_adds_oracle_labelled_samples_from_visited_states(tiny_data, tiny_model_dir, tmp_path):
    """The tiny learned planner drives; every state it visits is labelled by the oracle; the round
    aggregates with the demonstrations through --data a,b."""
    out = tmp_path / "dagger"
    rc = generate(
        [
            "--out",
            str(out),
            "--tiny",
            "--driver",
            "vadv2",
            "--planner-dir",
            str(tiny_model_dir),
            "--train-episodes",
            "1",
            "--val-episodes",
            "0",
            "--test-episodes",
            "0",
            "--duration",
            "6",
            "--seed-offset",
            "500000",
            "--scenes",
            "highway-2lane",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["driver"] == "vadv2" and manifest["seed_offset"] == 500000
    rounds = load_split(out, "train")
    assert set(rounds.arrays["episode_seed"]) == {SPLIT_SEED_BASE["train"] + 500000}
    # 6 s at 2 Hz; the first step fills the tiny model's 2-frame history: up to 11 labelled states.
    assert 3 <= len(rounds) <= 11
    traj = rounds.arrays["trajectory"]
    assert traj.shape[1:] == (6, 2) and np.isfinite(traj).all()
    assert (np.diff(traj[:, :, 0], axis=1) > 0).all()  # the oracle drives forward
    assert rounds.arrays["map_valid"].any(axis=1).all()  # map targets recorded at every state
    # Recovery samples index their own frames, with a full sensor history behind each.
    assert rounds.arrays["frame_index"].min() >= 1 and rounds.arrays["frame_index"].max() < len(rounds.frames)
    demos = load_split(tiny_data, "train")
    both = load_split(f"{tiny_data},{out}", "train")
    assert len(both) == len(demos) + len(rounds)
    np.testing.assert_array_equal(
        both.images(np.array([len(demos)]), 2)[0], rounds.images(np.array([0]), 2)[0]
    )


def test_the_dagger_driver_drives_as_its_export_is_served(tiny_model_dir, tmp_path):
    """An export whose manifest names a post-solver drives its refined plans while it collects, so
    the states visited are the served planner's; the data's manifest says so."""
    own = tmp_path / "own"
    shutil.copytree(tiny_model_dir, own)
    manifest = json.loads((own / "manifest.json").read_text())
    (own / "manifest.json").write_text(json.dumps({**manifest, "post_solver": {"refine_tolerance": 1.0}}))

    def collect(planner, out):
        argv = ["--out", str(out), "--tiny", "--driver", "vadv2", "--planner-dir", str(planner)]
        argv += ["--train-episodes", "1", "--val-episodes", "0", "--test-episodes", "0", "--duration", "6"]
        return generate([*argv, "--scenes", "highway-2lane", "--workers", "1"])

    states = {}
    for planner in (tiny_model_dir, own):
        out = tmp_path / f"dagger-{planner.name}"
        assert collect(planner, out) == 0
        tolerance = json.loads((out / "manifest.json").read_text())["refine_tolerance"]
        states[tolerance] = load_split(out, "train").arrays["ego_state"]
    # Resuming the folder with another driving is refused, not mixed into one data set.
    assert collect(tiny_model_dir, tmp_path / f"dagger-{own.name}") == 2
    assert set(states) == {0.0, 1.0}
    # The same seed, another ride: the refined plans visit other speeds and accelerations.
    n = min(len(states[0.0]), len(states[1.0]))
    assert not np.allclose(states[0.0][:n], states[1.0][:n])


def test_dart_labels_every_visited_state(tmp_path):
    out = tmp_path / "dart"
    rc = generate(
        [
            "--out",
            str(out),
            "--tiny",
            "--driver",
            "dart",
            "--train-episodes",
            "1",
            "--val-episodes",
            "0",
            "--test-episodes",
            "0",
            "--duration",
            "8",
            "--scenes",
            "highway-3lane",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    split = load_split(out, "train")
    # 8 s at 2 Hz after a 1-step history: states are labelled at consecutive steps until the episode
    # ends (a perturbation may end it in a crash) or the oracle finds no crash-free plan.
    index = split.arrays["frame_index"]
    assert 8 <= len(split) <= 15 and index[0] == 1 and (np.diff(index) >= 1).all()
    # The perturbations move the car off the expert's path, and the oracle's labels pull it back.
    assert np.abs(split.arrays["trajectory"][:, -1, 1]).max() > 0.5
