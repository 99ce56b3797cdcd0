import torch

from tests.conftest import synthetic_batch
from vadv2.models.losses import sample_vocab_subset, vadv2_loss
from vadv2.models.model import VADv2
from vadv2.models.scene_tokens import SceneTokens


def scene_and_inputs(model, config, b=3, seed=0):
    batch = synthetic_batch(config, b, seed)
    scene, _ = model.scene_encoder(batch["images"])
    return scene, batch["navi"], batch["ego_state"]


def test_padded_scene_tokens_do_not_change_logits(tiny_model, tiny):
    scene, navi, ego = scene_and_inputs(tiny_model, tiny)
    with torch.no_grad():
        ref = tiny_model.planner(scene, navi, ego).logits
        for group in ("map", "agent", "image"):
            padded = scene.pad(group, extra=5, value=123.0)
            torch.testing.assert_close(
                tiny_model.planner(padded, navi, ego).logits, ref, rtol=1e-5, atol=1e-5
            )


def test_fully_masked_group_is_defined(tiny_model, tiny):
    scene, navi, ego = scene_and_inputs(tiny_model, tiny)
    masks = {**scene.masks, "agent": torch.zeros_like(scene.masks["agent"])}
    with torch.no_grad():
        logits = tiny_model.planner(SceneTokens(scene.tokens, masks), navi, ego).logits
        # An empty group (M = 0) means the same as a fully masked one: only the null token is attended.
        tokens = {**scene.tokens, "agent": scene.tokens["agent"][:, :0]}
        empty = {**scene.masks, "agent": scene.masks["agent"][:, :0]}
        no_agents = tiny_model.planner(SceneTokens(tokens, empty), navi, ego).logits
    assert torch.isfinite(logits).all()
    torch.testing.assert_close(no_agents, logits, rtol=1e-5, atol=1e-5)


def test_each_trajectory_is_scored_independently(tiny_model, tiny):
    # No self-attention across the vocabulary: scoring a subset gives the same logits.
    scene, navi, ego = scene_and_inputs(tiny_model, tiny)
    index = torch.tensor([5, 0, 17, 63])
    with torch.no_grad():
        full = tiny_model.planner(scene, navi, ego).logits
        part = tiny_model.planner(scene, navi, ego, vocab_index=index).logits
    torch.testing.assert_close(part, full[:, index], rtol=1e-5, atol=1e-5)


def test_scene_changes_the_plan(tiny_model, tiny):
    s1, navi, ego = scene_and_inputs(tiny_model, tiny, seed=1)
    s2, _, _ = scene_and_inputs(tiny_model, tiny, seed=2)
    with torch.no_grad():
        assert not torch.allclose(
            tiny_model.planner(s1, navi, ego).logits, tiny_model.planner(s2, navi, ego).logits
        )


def _loss_for(model, config, batch):
    vocab_index, local, correction = sample_vocab_subset(
        batch["target_index"], config.vocab_size, config.train_vocab_subset
    )
    out, pred = model(batch["images"], batch["navi"], batch["ego_state"], vocab_index)
    return vadv2_loss(config, out, pred, batch, local, vocab_index, correction)


def test_gradient_reaches_every_parameter(tiny):
    for planner in ("probabilistic", "deterministic"):
        config = tiny.replace(planner=planner)
        torch.manual_seed(0)
        model = VADv2(config, torch.randn(config.vocab_size, config.num_waypoints, 2) * 10).train()
        batch = synthetic_batch(config, 4)
        _loss_for(model, config, batch)["total"].backward()
        # Every loss on the logits goes through a softmax, which a common shift leaves unchanged: the
        # score head's last bias has an exactly-zero gradient in exact arithmetic (only float noise
        # ever made it look otherwise), so it is the one parameter not asked to learn.
        shift_invariant = {"planner.score.2.bias"} if planner == "probabilistic" else set()
        missing = [
            n
            for n, p in model.named_parameters()
            if n not in shift_invariant
            and (p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)
        ]
        assert not missing, f"{planner}: no gradient for {missing}"


def test_short_training_run_reduces_loss(tiny):
    torch.manual_seed(0)
    model = VADv2(tiny, torch.randn(tiny.vocab_size, tiny.num_waypoints, 2) * 10).train()
    batch = synthetic_batch(tiny, 8, seed=3)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for step in range(40):
        torch.manual_seed(step)
        parts = _loss_for(model, tiny, batch)
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
        losses.append({k: float(v.detach()) for k, v in parts.items()})
    first, last = losses[0], losses[-1]
    assert last["total"] < 0.7 * first["total"]
    assert last["distribution"] < 0.5 * first["distribution"]
    assert last["agent"] < first["agent"] and last["map"] < first["map"]


def test_plan_returns_ranked_proposals(tiny_model, tiny):
    batch = synthetic_batch(tiny, 2)
    traj, probs = tiny_model.plan(batch["images"], batch["navi"], batch["ego_state"], top_k=5)
    assert traj.shape == (2, 5, tiny.num_waypoints, 2) and probs.shape == (2, 5)
    assert (probs[:, :-1] >= probs[:, 1:]).all() and (probs.sum(-1) <= 1 + 1e-6).all()


def test_deterministic_planner_regresses_one_trajectory(tiny):
    config = tiny.replace(planner="deterministic")
    model = VADv2(config, torch.zeros(config.vocab_size, config.num_waypoints, 2)).eval()
    batch = synthetic_batch(config, 2)
    traj, probs = model.plan(batch["images"], batch["navi"], batch["ego_state"])
    assert traj.shape == (2, 1, config.num_waypoints, 2) and torch.equal(probs, torch.ones(2, 1))
