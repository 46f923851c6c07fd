"""Gradient accumulation: the mean of per-batch gradients, only for the targets, nothing left behind."""

import pytest
import torch
from torch import nn

from lerobot_orthoskill.gradients import accumulate_gradients


def setup():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(6, 8), nn.Tanh(), nn.Linear(8, 3))
    batches = [(torch.randn(4, 6), torch.randn(4, 3)) for _ in range(5)]

    def loss_fn(batch):
        x, y = batch
        return (model(x) - y).square().mean()

    return model, batches, loss_fn


def test_mean_of_batch_gradients_for_targets_only():
    model, batches, loss_fn = setup()
    target = model[0].weight
    expected = torch.zeros_like(target)
    for b in batches:
        expected += torch.autograd.grad(loss_fn(b), target)[0]
    expected /= len(batches)
    frozen_before = model[2].weight.requires_grad
    grads = accumulate_gradients(model, {"first": target}, batches, loss_fn, progress=False)
    torch.testing.assert_close(grads["first"], expected)
    assert grads["first"].dtype == torch.float32
    # No grad buffers kept, requires_grad restored, non-targets never got a gradient.
    assert all(p.grad is None for p in model.parameters())
    assert model[2].weight.requires_grad == frozen_before and target.requires_grad


def test_caps_on_batches_and_fraction():
    model, batches, loss_fn = setup()
    target = {"w": model[2].weight}
    first_two = accumulate_gradients(model, target, batches[:2], loss_fn, progress=False)
    assert torch.allclose(
        accumulate_gradients(model, target, batches, loss_fn, max_batches=2, progress=False)["w"], first_two["w"]
    )
    assert torch.allclose(
        accumulate_gradients(model, target, batches, loss_fn, fraction=0.4, progress=False)["w"], first_two["w"]
    )
    with pytest.raises(ValueError, match="fraction"):
        accumulate_gradients(model, target, batches, loss_fn, fraction=1.5)


def test_restores_train_mode_and_frozen_flags():
    model, batches, loss_fn = setup()
    model.train()
    model[0].requires_grad_(False)
    accumulate_gradients(model, {"w": model[0].weight}, batches, loss_fn, progress=False)
    assert model.training and not model[0].weight.requires_grad


def test_empty_data_and_bad_loss_are_clear_errors():
    model, _, loss_fn = setup()
    with pytest.raises(ValueError, match="empty"):
        accumulate_gradients(model, {"w": model[0].weight}, [], loss_fn, progress=False)
    nan_batch = [(torch.full((2, 6), float("nan")), torch.zeros(2, 3))]
    with pytest.raises(ValueError, match="not finite"):
        accumulate_gradients(model, {"w": model[0].weight}, nan_batch, loss_fn, progress=False)


def test_a_stale_training_gradient_neither_leaks_in_nor_gets_lost():
    model = torch.nn.Linear(3, 2)
    batches = [torch.randn(4, 3) for _ in range(2)]
    loss = lambda x: model(x).square().mean()  # noqa: E731
    clean = accumulate_gradients(model, {"w": model.weight}, batches, loss, progress=False)["w"]
    stale = torch.full_like(model.weight, 7.0)
    model.weight.grad = stale.clone()
    again = accumulate_gradients(model, {"w": model.weight}, batches, loss, progress=False)["w"]
    torch.testing.assert_close(again, clean)
    assert torch.equal(model.weight.grad, stale)


def test_gradient_batches_are_full_seeded_and_capped():
    from lerobot_orthoskill.gradients import gradient_batches

    batches = gradient_batches(50, 8, seed=3)
    assert len(batches) == 6 and all(len(b) == 8 for b in batches)  # the partial last batch is dropped
    assert len({i for b in batches for i in b}) == 48 and all(0 <= i < 50 for b in batches for i in b)
    assert batches == gradient_batches(50, 8, seed=3) and batches != gradient_batches(50, 8, seed=4)
    assert gradient_batches(50, 8, seed=3, max_batches=2) == batches[:2]
    assert len(gradient_batches(50, 8, seed=3, fraction=0.25)) == 2  # ceil(0.25 · 6)
    assert gradient_batches(5, 8, seed=0) == [gradient_batches(5, 5, seed=0)[0]]  # a batch is at most the data
    with pytest.raises(ValueError, match="fraction"):
        gradient_batches(50, 8, seed=0, fraction=0.0)
