"""Eqs. 1-5 against values worked out by hand on 2x2 tensors."""

from __future__ import annotations

import pytest
import torch

from followerml import losses

# H (raw ReLU output) of frame t and of its partner, and the target mask.
H_T = torch.tensor([[0.5, 2.0], [0.0, 0.8]])
H_N = torch.tensor([[0.1, 1.5], [0.3, 0.8]])
TARGET = torch.tensor([[True, False], [False, True]])


def test_clip_is_min_h_1() -> None:
    assert torch.equal(losses.clip_heatmap(H_T), torch.tensor([[0.5, 1.0], [0.0, 0.8]]))


def test_weight_map() -> None:
    assert torch.allclose(losses.weight_map(TARGET, 0.01), torch.tensor([[1.0, -0.01], [-0.01, 1.0]]))


def test_hinge_loss_by_hand() -> None:
    # P*M = [0.5, 1*(-0.01), 0*(-0.01), 0.8] -> sum 1.29 -> mean 0.3225 -> L_H = -0.3225
    assert losses.hinge_loss(H_T, TARGET, 0.01).item() == pytest.approx(-0.3225, abs=1e-7)
    # P2*M = [0.1, -0.01, -0.003, 0.8] -> sum 0.887 -> mean 0.22175
    assert losses.hinge_loss(H_N, TARGET, 0.01).item() == pytest.approx(-0.22175, abs=1e-7)
    # w = 0: background costs nothing; only the target reward counts: (0.5 + 0.8) / 4
    assert losses.hinge_loss(H_T, TARGET, 0.0).item() == pytest.approx(-0.325, abs=1e-7)


def test_siamese_loss_by_hand() -> None:
    # P_t - P_n = [0.4, 1 - 1, -0.3, 0] -> squares [0.16, 0, 0.09, 0] -> mean 0.0625
    assert losses.siamese_loss(H_T, H_N).item() == pytest.approx(0.0625, abs=1e-7)


def test_total_loss_by_hand() -> None:
    loss, lh, ls = losses.total_loss(H_T, H_N, TARGET, TARGET, 0.01, 0.1)
    # L_H averaged over both branches: -(0.3225 + 0.22175) / 2 = -0.272125
    assert lh.item() == pytest.approx(-0.272125, abs=1e-7)
    assert ls.item() == pytest.approx(0.0625, abs=1e-7)
    # L = L_H + w_s L_S = -0.272125 + 0.00625
    assert loss.item() == pytest.approx(-0.265875, abs=1e-7)


def test_gradient_flows_only_below_one() -> None:
    h = H_T.clone().requires_grad_(True)
    losses.hinge_loss(h, TARGET, 0.01).backward()
    # d(-mean(P*M))/dH = -M/4 where H < 1, 0 where clipped (H = 2.0).
    assert torch.allclose(h.grad, torch.tensor([[-0.25, 0.0], [0.0025, -0.25]]))


def test_w_ramp() -> None:
    assert losses.ramped_w(0, 300) == 0.0
    assert losses.ramped_w(150, 300) == pytest.approx(0.005)
    assert losses.ramped_w(300, 300) == pytest.approx(0.01)
    assert losses.ramped_w(10_000, 300) == pytest.approx(0.01)
    assert losses.ramped_w(5, 0) == pytest.approx(0.01)


def test_w_ramp_from_a_start_value() -> None:
    assert losses.ramped_w(0, 100, 0.01, 0.03) == pytest.approx(0.03)
    assert losses.ramped_w(50, 100, 0.01, 0.03) == pytest.approx(0.02)
    assert losses.ramped_w(100, 100, 0.01, 0.03) == pytest.approx(0.01)
    assert losses.ramped_w(500, 100, 0.01, 0.03) == pytest.approx(0.01)


def test_balanced_w_zeroes_the_weight_map_sum() -> None:
    # 2 target pixels of 8: w = 2/6; then sum(M) = 2 - 6 * (1/3) = 0
    target = torch.tensor([[True, True, False, False], [False, False, False, False]])
    w = losses.balanced_w(target.float().mean().item())
    assert w == pytest.approx(1 / 3)
    assert losses.weight_map(target, w).sum().item() == pytest.approx(0.0, abs=1e-6)
