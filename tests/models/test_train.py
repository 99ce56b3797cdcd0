import json
import os
import subprocess
import sys

import numpy as np
import torch

from vadv2.evaluation.evaluate import main as evaluate
from vadv2.models.checkpoint import load_checkpoint
from vadv2.models.vocabulary import load_vocabulary


def test_training_learns_and_records_provenance(tiny_run):
    model, provenance = load_checkpoint(tiny_run / "last.pt")
    history = provenance["history"]
    assert len(history) == 4
    assert history[-1]["val_distribution"] < history[0]["val_distribution"]
    assert provenance["seed"] == 0 and provenance["data_manifest_sha256"]
    vocab, meta = load_vocabulary(tiny_run / "vocabulary.npy")
    assert torch.equal(model.vocabulary, torch.from_numpy(vocab))
    report = meta["report"]
    assert meta["method"] == "kmedoids" and {"fts", "kmeans", "kmedoids"} <= set(report)
    assert report["kmedoids"]["avg_l2"] >= 0


def test_only_the_probabilistic_planner_labels_conflicts(tiny_run, tiny_baseline):
    # Same vocabulary and data: the same best matches; the baseline's loss reads no conflicts.
    with (
        np.load(tiny_run / "labels-train.npz") as vadv2,
        np.load(tiny_baseline.parent / "labels-train.npz") as det,
    ):
        np.testing.assert_array_equal(vadv2["target_index"], det["target_index"])
        assert vadv2["conflict_bits"].any() and not det["conflict_bits"].any()
        assert vadv2["conflict_bits"].shape == det["conflict_bits"].shape


def test_resume_continues_from_last_epoch(tiny_data, tiny_run, tmp_path):
    from vadv2.models.train import main as train

    args = [
        "--data",
        str(tiny_data),
        "--out",
        str(tmp_path),
        "--tiny",
        "--batch-size",
        "16",
        "--val-samples",
        "16",
        "--train-vocab-subset",
        "24",
        "--conflict-weight",
        "2.5",
        "--conflict-brake",
        "4",
    ]
    assert train([*args, "--epochs", "1"]) == 0
    assert train([*args, "--epochs", "2", "--resume"]) == 0
    model, provenance = load_checkpoint(tmp_path / "last.pt")
    assert [h["epoch"] for h in provenance["history"]] == [0, 1]
    # the flags reach the config the loss uses
    assert (model.config.train_vocab_subset, model.config.conflict_weight) == (24, 2.5)
    assert model.config.conflict_brake == 4.0
    # Stopping-gap labels add conflicts to the overlap labels (same data and vocabulary) and drop none.
    with np.load(tiny_run / "labels-train.npz") as plain, np.load(tmp_path / "labels-train.npz") as braking:
        np.testing.assert_array_equal(plain["target_index"], braking["target_index"])
        assert not (plain["conflict_bits"] & ~braking["conflict_bits"]).any()


def test_init_fine_tunes_from_a_checkpoint(tiny_data, tiny_run, tmp_path):
    from vadv2.models.train import main as train

    start, _ = load_checkpoint(tiny_run / "last.pt")
    args = [
        "--data",
        str(tiny_data),
        "--out",
        str(tmp_path),
        "--init",
        str(tiny_run / "last.pt"),
        "--epochs",
        "1",
        "--max-steps",
        "2",
        "--batch-size",
        "16",
        "--val-samples",
        "16",
    ]
    assert train(args) == 0
    tuned, provenance = load_checkpoint(tmp_path / "last.pt")
    assert tuned.config == start.config and torch.equal(tuned.vocabulary, start.vocabulary)
    # The ego normalisation comes from the checkpoint, not from the data; the weights moved from the start.
    assert torch.equal(
        tuned.state_dict()["planner.ego_state.mean"], start.state_dict()["planner.ego_state.mean"]
    )
    moved = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start.state_dict()[k])]
    assert moved and provenance["history"][0]["step"] == 2
    assert train([*args, "--tiny"]) == 2  # --init fixes the config: a clashing flag is refused


def test_init_with_a_new_vocabulary_keeps_the_weights_and_the_token_transform(tiny_data, tiny_run, tmp_path):
    from vadv2.models.train import main as train

    start, _ = load_checkpoint(tiny_run / "last.pt")
    args = ["--data", str(tiny_data), "--out", str(tmp_path), "--init", str(tiny_run / "last.pt")]
    args += ["--epochs", "1", "--max-steps", "1", "--batch-size", "16", "--val-samples", "16", "--lr", "0"]
    assert train([*args, "--vocab-method", "fts"]) == 0
    tuned, _ = load_checkpoint(tmp_path / "last.pt")
    vocab, meta = load_vocabulary(tmp_path / "vocabulary.npy")
    assert meta["method"] == "fts" and torch.equal(tuned.vocabulary, torch.from_numpy(vocab))
    assert not torch.equal(tuned.vocabulary, start.vocabulary)
    # lr 0: every weight and the planning-token standardisation are the checkpoint's, only the entries changed.
    changed = {k for k, v in tuned.state_dict().items() if not torch.equal(v, start.state_dict()[k])}
    assert changed == {"planner.vocabulary"}
    assert train([*args, "--vocab-method", "fts", "--vocabulary", str(tmp_path / "vocabulary.npy")]) == 2
    np.save(tmp_path / "short.npy", vocab[:5])
    assert train([*args, "--vocabulary", str(tmp_path / "short.npy")]) == 2  # not the config's N


def test_torchrun_ddp_two_processes(tiny_data, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29531",
        "-m",
        "vadv2.models.train",
        "--data",
        str(tiny_data),
        "--out",
        str(tmp_path),
        "--tiny",
        "--epochs",
        "1",
        "--max-steps",
        "3",
        "--batch-size",
        "8",
        "--val-samples",
        "16",
    ]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    _, provenance = load_checkpoint(tmp_path / "last.pt")
    assert provenance["world_size"] == 2 and provenance["history"][0]["step"] == 3


def test_open_loop_report(tiny_data, tiny_run, tiny_baseline, tmp_path):
    out = tmp_path / "report.json"
    picture = tmp_path / "scene.png"
    assert (
        evaluate(
            [
                "open-loop",
                str(tiny_run / "best.pt"),
                "--baseline",
                str(tiny_baseline),
                "--data",
                str(tiny_data),
                "--out",
                str(out),
                "--picture",
                str(picture),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    for key in ("l2_1s", "l2_2s", "l2_3s", "collision_1s", "collision_3s"):
        assert report["vadv2"][key] >= 0
    assert set(report["targets"]) == {
        "collision_3s_not_above_deterministic",
        "l2_3s_within_1.1x_deterministic",
        "ece_at_most_0.05",
    }
    assert report["deterministic"]["planner"] == "deterministic"
    assert all(isinstance(v, bool) for v in report["targets"].values())
    assert 0 <= report["vadv2"]["calibration"]["ece"] <= 1
    assert picture.stat().st_size > 1000


def test_auto_precision_is_bf16_only_where_the_hardware_runs_it(monkeypatch):
    from vadv2.models.train import resolve_precision

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_precision("fp32", cuda) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("auto", cuda) == "bf16"
    # A CPU without oneDNN's bf16 kernels would emulate it (~30x slower on an AVX2-only Zen 3).
    for native, expected in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda n=native: n)
        assert resolve_precision("auto", cpu) == expected
