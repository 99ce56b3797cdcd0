"""The command lines refuse bad values at parse time (argparse's usage line, exit 2), before any
work: a negative episode count or a NaN duration once started workers that never finished."""

from pathlib import Path

import pytest

from vadv2.evaluation.evaluate import main as eval_main
from vadv2.exporter.export import main as export_main
from vadv2.models.data.generate import main as data_main
from vadv2.models.train import main as train_main


@pytest.mark.parametrize(
    ("main", "argv", "message"),
    [
        (export_main, ["x.pt", "--threshold", "2"], "--threshold: expected a number in [0, 1]"),
        (export_main, ["x.pt", "--threshold", "nan"], "--threshold: expected a finite number"),
        (export_main, ["x.pt", "--version", "../../x"], "--version: expected a version number"),
        (export_main, ["x.pt", "--name", "../esc"], "--name: expected a model name"),
        (export_main, ["x.pt", "--parity-samples", "0"], "--parity-samples: expected an integer >= 1"),
        (data_main, ["--train-episodes", "-5"], "--train-episodes: expected an integer >= 0"),
        (data_main, ["--duration", "nan"], "--duration: expected a finite number"),
        (data_main, ["--workers", "0"], "--workers: expected an integer >= 1"),
        (eval_main, ["closed-loop", "--episodes", "-5"], "--episodes: expected an integer >= 1"),
        (eval_main, ["closed-loop", "--thresholds", "0.1,x"], "--thresholds: expected a number"),
        (eval_main, ["closed-loop", "--threshold", "3"], "--threshold: expected a number in [0, 1]"),
        (train_main, ["--lr", "nan"], "--lr: expected a finite number"),
        (train_main, ["--lr", "-1"], "--lr: expected a number >= 0"),
        (train_main, ["--weight-decay", "-0.1"], "--weight-decay: expected a number >= 0"),
        (train_main, ["--epochs", "0"], "--epochs: expected an integer >= 1"),
        (train_main, ["--batch-size", "0"], "--batch-size: expected an integer >= 1"),
        (train_main, ["--max-steps", "-3"], "--max-steps: expected an integer >= 0"),
        (train_main, ["--val-samples", "0"], "--val-samples: expected an integer >= 1"),
        (train_main, ["--threads", "-1"], "--threads: expected an integer >= 0"),
    ],
)
def test_bad_values_are_usage_errors(main, argv, message, capsys):
    """(Before, vadv2-train --epochs 0 or --max-steps -3 trained nothing and exited 0, and --lr nan
    was torch's traceback after the labels were built.)"""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "atlantis", "--policies", "vadv2"], "--env atlantis"),
        (
            ["--env", "highway-2lane", "--env-config", '{"lanes_count": "x"}', "--policies", "vadv2"],
            "lanes_count",
        ),
        (["--policies", "deterministic"], "needs --baseline"),
        # configurations a user might try: each was once a traceback or a silently wrong report
        (["--policies", "vadv2", "--gif", "x.gif", "--gif-policy", "deterministic"], "needs --baseline"),
        (["--policies", "vadv2", "--env-config", '{"duration": 0}'], "may not set ['duration']"),
        (["--policies", "vadv2", "--env-config", '{"observation": {"type": "Kinematics"}}'], "may not set"),
        (["--policies", "vadv2", "--env", "racetrack-v0"], "racetrack-v0 is not supported"),
        (["--policies", "vadv2", "--env", "highway-dense,intersection-v0"], "intersection-v0 on its own"),
    ],
)
def test_closed_loop_refuses_a_bad_environment_before_any_episode(argv, message, capsys, tiny_model_dir):
    assert eval_main(["closed-loop", "--model-dir", str(tiny_model_dir), "--episodes", "1", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_vadv2_data_refuses_a_file_as_out_and_a_bad_planner_dir(tmp_path, capsys):
    from vadv2.evaluation.data import main as recovery_main

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert data_main(["--out", str(a_file), "--train-episodes", "1"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert (
        recovery_main(["--out", str(tmp_path / "d"), "--driver", "vadv2", "--planner-dir", str(tmp_path)])
        == 2
    )
    assert "--planner-dir" in capsys.readouterr().err


def test_a_data_folder_without_shards_is_named_and_leaves_no_empty_version(tiny_checkpoint, tmp_path, capsys):
    (tmp_path / "manifest.json").write_text('{"x": 1}')
    repo = tmp_path / "repo"
    assert export_main([str(tiny_checkpoint), "--data", str(tmp_path), "--out", str(repo)]) == 2
    assert "not a vadv2-data manifest" in capsys.readouterr().err
    assert not repo.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--batch-size", "100000"], "fewer than one batch of 100000: lower --batch-size"),
        (["--vocab-size", "100000"], "cannot draw a vocabulary of 100000 trajectories from"),
    ],
)
def test_training_refuses_data_too_small_for_its_batch_or_vocabulary(
    tiny_data, tmp_path, argv, message, capsys
):
    """A batch larger than the training split made a run of no steps exit 0 with an untrained
    best.pt; a vocabulary larger than it was a traceback from the sampler."""
    rc = train_main(["--data", str(tiny_data), "--out", str(tmp_path / "run"), "--tiny", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "best.pt").exists()


def test_wrong_pairings_of_checkpoint_data_and_planner_are_one_line(
    tiny_run, tiny_data, tiny_model_dir, tmp_path, capsys
):
    """A probabilistic checkpoint as the deterministic baseline was driven and reported as the
    "deterministic" row; a full-size checkpoint on --tiny data, or a --tiny export driving full-size
    data, were tracebacks; a --seed-offset past the split's seeds left an empty --out."""
    from vadv2.evaluation.data import main as recovery_main

    ckpt = str(tiny_run / "best.pt")
    cl = ["closed-loop", "--model-dir", str(tiny_model_dir), "--episodes", "1"]
    assert eval_main([*cl, "--policies", "deterministic", "--baseline", ckpt]) == 2
    assert "is a probabilistic checkpoint" in capsys.readouterr().err
    assert eval_main(["open-loop", ckpt, "--data", str(tiny_data), "--baseline", ckpt]) == 2
    assert "is a probabilistic checkpoint" in capsys.readouterr().err
    shipped = Path(__file__).resolve().parents[2] / "models" / "default" / "vadv2.pt"
    assert eval_main(["open-loop", str(shipped), "--data", str(tiny_data)]) == 2
    assert "expects 64x192 frames, the data holds 32x64" in capsys.readouterr().err
    out = tmp_path / "d"
    assert recovery_main(["--out", str(out), "--driver", "vadv2", "--planner-dir", str(tiny_model_dir)]) == 2
    assert "export a model of the same sensor" in capsys.readouterr().err
    assert data_main(["--out", str(out), "--tiny", "--seed-offset", "999999", "--train-episodes", "2"]) == 2
    assert "leave the split's range" in capsys.readouterr().err
    assert not out.exists()
