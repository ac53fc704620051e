"""Lovász-softmax against hand-computed cases (Berman et al. 2018, algorithm 1)."""

import pytest
import torch

from occvla.models.lovasz import lovasz_softmax


def _probs_from_class1(p1: list[float]) -> torch.Tensor:
    """Two-class probabilities (B=1, C=2, N) from the class-1 probability of each position."""
    p1_t = torch.tensor(p1)
    return torch.stack([1.0 - p1_t, p1_t]).unsqueeze(0)


def test_perfect_prediction_gives_zero():
    labels = torch.tensor([[0, 2, 1, 1, 2]])
    probs = torch.nn.functional.one_hot(labels, 3).permute(0, 2, 1).float()
    assert lovasz_softmax(probs, labels).item() == pytest.approx(0.0, abs=1e-7)


def test_two_class_toy_matches_hand_computed_jaccard_extension():
    # labels [1, 0, 1], p(class 1) = [0.9, 0.4, 0.3].
    # class 1: errors [0.1, 0.4, 0.7] -> sorted 0.7 (fg), 0.4 (bg), 0.1 (fg); |fg| = 2
    #   J = 1 - 1/2, 1 - 1/3, 1 - 0/3 = 0.5, 2/3, 1 -> steps 0.5, 1/6, 1/3
    #   loss = 0.7 * 0.5 + 0.4 / 6 + 0.1 / 3 = 0.45
    # class 0: errors [0.1, 0.4, 0.7] -> sorted 0.7 (bg), 0.4 (fg), 0.1 (bg); |fg| = 1
    #   J = 1 - 1/2, 1 - 0/2, 1 - 0/3 = 0.5, 1, 1 -> steps 0.5, 0.5, 0
    #   loss = 0.7 * 0.5 + 0.4 * 0.5 = 0.55
    # mean over the two present classes = 0.5
    labels = torch.tensor([[1, 0, 1]])
    loss = lovasz_softmax(_probs_from_class1([0.9, 0.4, 0.3]), labels)
    assert loss.item() == pytest.approx(0.5, abs=1e-6)


def test_hard_prediction_equals_one_minus_iou_over_present_classes():
    # labels [0, 0, 1, 1], prediction [0, 1, 1, 1]: IoU_0 = 1/2, IoU_1 = 2/3; class 2 absent.
    labels = torch.tensor([[0, 0, 1, 1]])
    pred = torch.tensor([[0, 1, 1, 1]])
    probs = torch.nn.functional.one_hot(pred, 3).permute(0, 2, 1).float()
    expected = ((1 - 1 / 2) + (1 - 2 / 3)) / 2
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected, abs=1e-6)


def test_mask_equals_dropping_the_ignored_positions():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 4, 6, 3, generator=gen)
    labels = torch.randint(0, 5, (2, 4, 6, 3), generator=gen)
    valid = torch.rand(2, 4, 6, 3, generator=gen) > 0.4
    probs = logits.softmax(dim=1)
    masked = lovasz_softmax(probs, labels, valid)
    kept_probs = probs.movedim(1, -1)[valid].T.unsqueeze(0)  # (1, C, N_valid)
    kept_labels = labels[valid].unsqueeze(0)
    assert masked.item() == pytest.approx(lovasz_softmax(kept_probs, kept_labels).item(), abs=1e-6)
    # Changing labels and probabilities at ignored positions changes nothing.
    labels2 = torch.where(valid, labels, (labels + 1) % 5)
    probs2 = torch.where(valid.unsqueeze(1), probs, probs.flip(1))
    assert torch.equal(lovasz_softmax(probs2, labels2, valid), masked)


def test_empty_mask_gives_zero_with_finite_gradient():
    logits = torch.randn(1, 3, 4, requires_grad=True)
    labels = torch.tensor([[0, 1, 2, 0]])
    loss = lovasz_softmax(logits.softmax(1), labels, torch.zeros(1, 4, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(logits.grad).all()


def test_descending_the_loss_reaches_the_labels():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 4, 50, generator=gen, requires_grad=True)
    labels = torch.randint(0, 4, (1, 50), generator=gen)
    opt = torch.optim.SGD([logits], lr=50.0)
    first = None
    for _ in range(30):
        loss = lovasz_softmax(logits.softmax(1), labels)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    assert (logits.argmax(1) == labels).all()


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="class axis"):
        lovasz_softmax(torch.rand(1, 3, 4), torch.zeros(1, 5, dtype=torch.long))


def _reference_lovasz(probs_CN: torch.Tensor, labels_N: torch.Tensor) -> torch.Tensor:
    """Berman et al.'s algorithm 1 written plainly: one class at a time, autograd through the sort."""
    losses = []
    for c in range(probs_CN.shape[0]):
        fg = (labels_N == c).float()
        if fg.sum() == 0:
            continue
        errors, perm = (fg - probs_CN[c]).abs().sort(descending=True)
        fg_sorted = fg[perm]
        gts = fg_sorted.sum()
        jaccard = 1.0 - (gts - fg_sorted.cumsum(0)) / (gts + (1.0 - fg_sorted).cumsum(0))
        steps = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
        losses.append((errors * steps).sum())
    return torch.stack(losses).mean()


def test_matches_a_plain_per_class_reference_in_value_and_gradient():
    gen = torch.Generator().manual_seed(3)
    logits = torch.randn(1, 6, 200, generator=gen, dtype=torch.float64)
    labels = torch.randint(0, 5, (1, 200), generator=gen)  # class 5 absent
    ours_in = logits.clone().requires_grad_(True)
    ref_in = logits.clone().requires_grad_(True)
    ours = lovasz_softmax(ours_in.softmax(1), labels)
    ref = _reference_lovasz(ref_in.softmax(1)[0], labels[0])
    ours.backward()
    ref.backward()
    torch.testing.assert_close(ours.double(), ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours_in.grad, ref_in.grad, rtol=1e-4, atol=1e-6)
