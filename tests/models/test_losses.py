import math

import torch

from vadv2.models.losses import conflict_loss, distribution_loss, hungarian_match, sample_vocab_subset


def test_distribution_loss_is_cross_entropy_to_best_match():
    logits = torch.tensor([[2.0, 0.0, -1.0]])
    expected = -torch.log_softmax(logits, -1)[0, 0]
    torch.testing.assert_close(distribution_loss(logits, torch.tensor([0])), expected)


def test_conflict_loss_is_bounded_and_ignores_the_target():
    logits = torch.tensor([[5.0, 0.0, 0.0, 0.0]])
    target = torch.tensor([0])
    none = torch.zeros(1, 4, dtype=torch.bool)
    assert conflict_loss(logits, none, target) == 0
    # The best match is never a negative, even if labelled as conflicting.
    assert conflict_loss(logits, torch.tensor([[True, False, False, False]]), target) == 0
    p = torch.softmax(logits, -1)
    loss = conflict_loss(logits, torch.tensor([[False, True, True, False]]), target)
    torch.testing.assert_close(loss, -(torch.log(1 - p[0, 1]) + torch.log(1 - p[0, 2])))
    # Even with all mass on a conflicting entry the loss stays finite.
    assert torch.isfinite(conflict_loss(torch.tensor([[-50.0, 50.0]]), torch.tensor([[False, True]]), target))


def test_conflict_loss_pushes_mass_off_conflicts():
    logits = torch.zeros(1, 4, requires_grad=True)
    conflict_loss(logits, torch.tensor([[False, True, False, False]]), torch.tensor([0])).backward()
    assert logits.grad[0, 1] > 0 and (logits.grad[0, [0, 2, 3]] < 0).all()


def test_vocab_subset_contains_every_target():
    target = torch.tensor([7, 3, 7, 90])
    index, local, correction = sample_vocab_subset(target, 100, 16, torch.Generator().manual_seed(0))
    assert len(index) == 16 and len(set(index.tolist())) == 16
    assert torch.equal(index[local], target)
    # Targets are always in (q = 1, no correction); the 13 drawn from 97 others get log(97 / 13).
    assert torch.equal(correction[:3], torch.zeros(3))
    torch.testing.assert_close(correction[3:], torch.full((13,), math.log(97 / 13)))
    assert sample_vocab_subset(target, 100, 0)[0] is None


def test_corrected_subset_softmax_estimates_the_full_softmax():
    # With equal logits everywhere, the corrected sampled softmax gives the target exactly its
    # full-vocabulary probability 1/N.
    target = torch.tensor([4])
    index, local, correction = sample_vocab_subset(target, 1000, 50, torch.Generator().manual_seed(0))
    p = torch.softmax(torch.zeros(50) + correction, -1)[local]
    torch.testing.assert_close(p, torch.tensor([1 / 1000]))


def test_hungarian_match_finds_the_optimum():
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = hungarian_match(cost)
    assert cost[rows, cols].sum() == 5.0
