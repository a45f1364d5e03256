"""The paper's losses, eqs. 1-5.

P = min(H, 1) (eq. 1); M = 1 on target pixels and -w on background (eq. 2);
L_H = -mean(P * M) (eq. 3); L_S = mean((P_t - P_t+-1)^2) (eq. 4); L = L_H + w_s * L_S (eq. 5).
Means are over every pixel of the batch.

A warm-up loss (not the paper's; the model card says when a recipe used it) trains the same
network before eqs. 1-5 take over: a weighted logistic loss on the last layer's pre-ReLU output
z, with the logit ``WARMUP_GAIN * (z - 0.5)`` (0.5 is the boundary, H = 1 reads p = 0.95).
Eq. 3 has no gradient where P = min(H, 1) is clipped or the last ReLU is off, so a network that
starts with most pixels on one side of those edges learns slowly or not at all (the dead-ReLU
and all-on traps ``train.py`` watches for); the logistic loss has a gradient everywhere.
"""

from __future__ import annotations

import torch

W_DEFAULT = 0.01
WS_DEFAULT = 0.1


def clip_heatmap(h: torch.Tensor) -> torch.Tensor:
    """Eq. 1: P = min(H, 1)."""
    return torch.clamp(h, max=1.0)


def weight_map(target: torch.Tensor, w: float) -> torch.Tensor:
    """Eq. 2: M = 1 where target, -w elsewhere."""
    t = target.to(torch.float32)
    return t - w * (1.0 - t)


def hinge_loss(h: torch.Tensor, target: torch.Tensor, w: float) -> torch.Tensor:
    """Eq. 3: L_H = -mean(P * M)."""
    return -(clip_heatmap(h) * weight_map(target, w)).mean()


def siamese_loss(h_t: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
    """Eq. 4: L_S = mean((P_t - P_t+-1)^2)."""
    return ((clip_heatmap(h_t) - clip_heatmap(h_n)) ** 2).mean()


def total_loss(h_t: torch.Tensor, h_n: torch.Tensor, m_t: torch.Tensor, m_n: torch.Tensor,
               w: float, ws: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 5 over both Siamese branches: (L, L_H, L_S), L_H averaged over the two frames."""
    lh = 0.5 * (hinge_loss(h_t, m_t, w) + hinge_loss(h_n, m_n, w))
    ls = siamese_loss(h_t, h_n)
    return lh + ws * ls, lh, ls


def ramped_w(step: int, ramp_steps: int, w_final: float = W_DEFAULT, w_start: float = 0.0) -> float:
    """w moves linearly from w_start to w_final over the first ramp_steps optimizer steps, then
    stays at w_final (the loss itself is always eq. 3 with the current w).

    w_start = 0 is the ramp of the issue (with w = 0.01 from step 0 the final ReLU can die).
    ``balanced_w`` gives a start at which an undiscriminating network feels no net push up or
    down, which avoids both the dead-ReLU trap and its mirror image, the saturated all-on
    output (H >= 1 everywhere, where P = min(H, 1) has zero gradient)."""
    if ramp_steps <= 0:
        return w_final
    a = min(1.0, step / ramp_steps)
    return w_start + (w_final - w_start) * a


def balanced_w(target_frac: float) -> float:
    """The w at which sum(M) = 0 for the given target pixel fraction: target / background."""
    t = min(max(target_frac, 0.0), 0.5)
    return t / (1.0 - t)


WARMUP_GAIN = 6.0


def warmup_logistic_loss(z: torch.Tensor, target: torch.Tensor, w: float) -> torch.Tensor:
    """Mean over pixels of the logistic loss of ``WARMUP_GAIN * (z - 0.5)`` against the mask,
    target pixels weighted 1 and background w (the pixel weights of eq. 2, without the sign)."""
    t = target.to(z.dtype)
    per_px = torch.nn.functional.binary_cross_entropy_with_logits(
        WARMUP_GAIN * (z - 0.5), t, reduction="none")
    return (per_px * (t + w * (1.0 - t))).mean()


def warmup_total_loss(z_t: torch.Tensor, z_n: torch.Tensor, m_t: torch.Tensor, m_n: torch.Tensor,
                      w: float, ws: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The warm-up counterpart of :func:`total_loss`: (logistic + w_s * L_S, logistic, L_S), with
    L_S of eq. 4 on P = min(relu(z), 1), so the Siamese term is the same in both phases."""
    lg = 0.5 * (warmup_logistic_loss(z_t, m_t, w) + warmup_logistic_loss(z_n, m_n, w))
    ls = siamese_loss(torch.relu(z_t), torch.relu(z_n))
    return lg + ws * ls, lg, ls
