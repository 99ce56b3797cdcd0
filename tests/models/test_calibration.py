import json

import numpy as np
import pytest
import torch

from tests.conftest import synthetic_batch
from vadv2.evaluation.evaluate import main as evaluate
from vadv2.models.calibration import fit_temperature, fold_temperature, nll, top1_ece
from vadv2.models.checkpoint import load_checkpoint


def test_fit_recovers_the_temperature_the_labels_were_drawn_at():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(6000, 32, generator=g) * 3
    target = torch.multinomial((logits / 2.5).softmax(-1), 1, generator=g).squeeze(1)
    t = fit_temperature(logits, target)
    assert t == pytest.approx(2.5, rel=0.08)
    assert nll(logits, target, t) < nll(logits, target, 1.0)


def test_folding_divides_the_logits_and_keeps_the_ranking(tiny_model, tiny):
    batch = synthetic_batch(tiny)
    args = (batch["images"], batch["navi"], batch["ego_state"])
    before = tiny_model(*args)[0].logits
    fold_temperature(tiny_model, 0.5)
    after = tiny_model(*args)[0].logits
    torch.testing.assert_close(after, before / 0.5, rtol=1e-5, atol=1e-5)
    assert torch.equal(after.argmax(-1), before.argmax(-1))


def test_calibrate_cli_writes_a_calibrated_checkpoint_and_report(tiny_checkpoint, tiny_data, tmp_path):
    out, report, picture = tmp_path / "cal.pt", tmp_path / "cal.json", tmp_path / "rel.png"
    rc = evaluate(
        [
            "calibrate",
            str(tiny_checkpoint),
            "--data",
            str(tiny_data),
            "--out",
            str(out),
            "--report",
            str(report),
            "--picture",
            str(picture),
        ]
    )
    assert rc == 0
    r = json.loads(report.read_text())
    t = r["temperature"]
    assert r["objective"] == "nll" and "NLL" in r["fitted_on"]
    assert 0.05 <= t <= 20 and r["val_nll"]["after"] <= r["val_nll"]["before"] + 1e-9
    model, provenance = load_checkpoint(out)
    assert provenance["calibration"]["temperature"] == t
    original = load_checkpoint(tiny_checkpoint)[0]
    np.testing.assert_allclose(
        model.planner.score[-1].weight.detach().numpy(),
        original.planner.score[-1].weight.detach().numpy() / t,
        rtol=1e-6,
    )
    assert picture.stat().st_size > 1000


def test_the_top1_ece_objective_fits_the_switching_signal():
    # Top-1 right far more often than its probability says, and the true entry's probability
    # spread over near-equivalent others when wrong: NLL and top-1 ECE want different T.
    g = torch.Generator().manual_seed(1)
    s, n = 4000, 64
    logits = torch.randn(s, n, generator=g)
    target = torch.randint(0, n, (s,), generator=g)
    easy = torch.rand(s, generator=g) < 0.7
    logits[easy, target[easy]] += 2.0  # right and under-confident on easy scenes
    t_nll, t_ece = fit_temperature(logits, target), fit_temperature(logits, target, "top1_ece")
    assert top1_ece(logits, target, t_ece) < 0.04 and top1_ece(logits, target, t_nll) > 0.06
    assert nll(logits, target, t_nll) < nll(logits, target, t_ece)
