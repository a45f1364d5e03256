"""The segmentation network of the paper, exactly Table I.

conv 5x5 1->32, ReLU, maxpool 4; conv 5x5 32->64, ReLU, maxpool 2; transposed conv 3x3 64->32
stride 2, ReLU; concatenate with the layer-1 output (after its pooling, 32 channels at 1/4
resolution); transposed conv 5x5 64->1 stride 4, ReLU. 'Same' padding for the convolutions; the
transposed-convolution paddings make a 72x96 input give a 72x96 heatmap (H, W multiples of 8).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

# The layer list of Table I, as (kind, in, out, kernel, stride); tests compare against it.
TABLE_I: tuple[tuple[str, int, int, int, int], ...] = (
    ("conv", 1, 32, 5, 1),
    ("maxpool", 32, 32, 4, 4),
    ("conv", 32, 64, 5, 1),
    ("maxpool", 64, 64, 2, 2),
    ("deconv", 64, 32, 3, 2),
    ("concat", 64, 64, 0, 0),
    ("deconv", 64, 1, 5, 4),
)


class FollowerNet(nn.Module):
    """Input [N, 1, H, W] luma/255 in [0, 1]; output heatmap [N, 1, H, W] (ReLU, unbounded)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 32, 5, padding=2)
        self.pool1 = nn.MaxPool2d(4)
        self.conv2 = nn.Conv2d(32, 64, 5, padding=2)
        self.pool2 = nn.MaxPool2d(2)
        self.deconv1 = nn.ConvTranspose2d(64, 32, 3, stride=2, padding=1, output_padding=1)
        self.deconv2 = nn.ConvTranspose2d(64, 1, 5, stride=4, padding=1, output_padding=1)
        self.relu = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        l1 = self.pool1(self.relu(self.conv1(x)))
        l2 = self.pool2(self.relu(self.conv2(l1)))
        l3 = self.relu(self.deconv1(l2))
        cat = torch.cat([l3, l1], dim=1)
        return self.relu(self.deconv2(cat))


def layer_list(model: FollowerNet) -> list[tuple[str, int, int, int, int]]:
    """The model's layers in Table I's notation (for tests and the model card)."""
    m = model
    return [
        ("conv", m.conv1.in_channels, m.conv1.out_channels, m.conv1.kernel_size[0], m.conv1.stride[0]),
        ("maxpool", 32, 32, int(m.pool1.kernel_size), int(m.pool1.stride)),
        ("conv", m.conv2.in_channels, m.conv2.out_channels, m.conv2.kernel_size[0], m.conv2.stride[0]),
        ("maxpool", 64, 64, int(m.pool2.kernel_size), int(m.pool2.stride)),
        ("deconv", m.deconv1.in_channels, m.deconv1.out_channels, m.deconv1.kernel_size[0],
         m.deconv1.stride[0]),
        ("concat", m.deconv1.out_channels + m.conv1.out_channels,
         m.deconv1.out_channels + m.conv1.out_channels, 0, 0),
        ("deconv", m.deconv2.in_channels, m.deconv2.out_channels, m.deconv2.kernel_size[0],
         m.deconv2.stride[0]),
    ]


# -- The same network, laid out for fast training on a CPU ---------------------------------------
#
# ``train_forward`` computes exactly FollowerNet's function from FollowerNet's own parameters
# (so checkpoints, export and Table I are untouched), but in the shapes a CPU does quickly. The
# profile of the plain modules on this 2-core machine (batch 32 pairs) put 60 % of a step outside
# conv2: conv1 with one input channel runs at ~3 GMAC/s (its weight gradient alone 127 ms), and the
# two transposed convolutions' backward passes were slower than conv2's. Three rewrites:
# - conv1 + ReLU + 4x4 max-pool: every 4x4 pooling cell reads one 8x8 input window, so the 16
#   conv outputs of a cell are GEMM rows against a fixed expansion of the 5x5 kernel (one GEMM per
#   pool row: 40 window pixels x 128 = 4 positions x 32 channels); the pool is a max over the 16
#   positions, and the bias and ReLU come after it (both commute with the max);
# - each transposed convolution (stride s, kernel k, padding p, output padding s - 1) is a 2x2
#   convolution to s*s*C_out channels followed by a pixel shuffle: output phase r of a stride-s
#   transposed conv takes input q with tap r + p and input q + 1 with tap r + p - s;
# - channels-last activations for conv2 (oneDNN's fast layout on AVX2).
# ``tests/test_model.py`` checks the output and every parameter gradient against FollowerNet.


@functools.lru_cache(maxsize=None)
def _conv1_row_taps() -> torch.Tensor:
    """[4, 4, 40] index into the 5x5 kernel (25 = an appended zero) for each (pool row a, pool
    column b, pixel of window rows a..a+4): the 5 window rows a pool row's outputs read."""
    idx = torch.full((4, 4, 5, 8), 25, dtype=torch.long)
    for a in range(4):
        for b in range(4):
            for r in range(5):
                for s in range(8):
                    if 0 <= s - b < 5:
                        idx[a, b, r, s] = r * 5 + (s - b)
    return idx.view(4, 4, 40)


class _Conv1Pool(torch.autograd.Function):
    """max over a 4x4 pool cell of conv1 (no bias), from the cell's 8x8 input windows [M, 64] and
    the per-pool-row kernel expansion [4, 40, 128]: out [M, 32].

    One GEMM per pool row, on the 5 window rows that row's 4x32 outputs read (40 of the 64 pixels:
    0.625 of one 64x512 GEMM's work). The backward routes the gradient to the maximal positions
    from a float equality mask, split evenly among ties (as ``torch.amax`` does); ``Tensor.max``
    with indices and its scatter backward took twice as long. A tie between positions means equal
    outputs, which in practice means equal 5x5 patches (flat image regions), whose weight gradients
    are the same whichever position takes it, so this matches max pooling's first-index choice."""

    @staticmethod
    def forward(ctx, windows: torch.Tensor, w_rows: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ys = [torch.mm(windows[:, 8 * a:8 * a + 40], w_rows[a]).view(-1, 4, 32) for a in range(4)]
        out = ys[0].amax(1)
        for y in ys[1:]:
            torch.maximum(out, y.amax(1), out=out)
        ctx.save_for_backward(windows, out, *ys)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[None, torch.Tensor]:  # type: ignore[override]
        windows, out, *ys = ctx.saved_tensors
        top = out.unsqueeze(1)
        # The saved outputs become the masks in place (one backward per forward: no retain_graph)
        # so that this block touches no new memory: it is memory-bound.
        masks = [y.eq_(top) for y in ys]
        ties = masks[0].sum(1)
        for m in masks[1:]:
            ties += m.sum(1)
        share = (grad / ties).unsqueeze(1)
        d_rows = [torch.mm(windows[:, 8 * a:8 * a + 40].t(), masks[a].mul_(share).view(-1, 128))
                  for a in range(4)]
        return None, torch.stack(d_rows)


@functools.lru_cache(maxsize=None)
def _subpixel_taps(stride: int, kernel: int, padding: int) -> torch.Tensor:
    """[stride, 2] kernel index (``kernel`` = an appended zero) for each (output phase, input tap)."""
    idx = torch.full((stride, 2), kernel, dtype=torch.long)
    for r in range(stride):
        for t in range(2):
            k = r + padding - stride * t
            if 0 <= k < kernel:
                idx[r, t] = k
    return idx


def _subpixel_weight(w: torch.Tensor, stride: int, padding: int) -> torch.Tensor:
    """Transposed-conv weight [C_in, C_out, k, k] -> 2x2 conv weight [C_out*s*s, C_in, 2, 2]."""
    c_in, c_out, k, _ = w.shape
    idx = _subpixel_taps(stride, k, padding)
    wp = F.pad(w, (0, 1, 0, 1))  # index k reads zero
    wyx = wp[:, :, idx][..., idx]  # [C_in, C_out, s(ry), 2(ty), s(rx), 2(tx)]
    return wyx.permute(1, 2, 4, 0, 3, 5).reshape(c_out * stride * stride, c_in, 2, 2)


def _transposed_as_subpixel(x: torch.Tensor, conv: nn.ConvTranspose2d) -> torch.Tensor:
    s = conv.stride[0]
    y = F.conv2d(F.pad(x, (0, 1, 0, 1)), _subpixel_weight(conv.weight, s, conv.padding[0]))
    return F.pixel_shuffle(y, s) + conv.bias.view(1, -1, 1, 1)


def train_forward(model: FollowerNet, x: torch.Tensor, pre_relu: bool = False) -> torch.Tensor:
    """FollowerNet's heatmap H for ``x`` [N, 1, H, W] (H, W multiples of 8), in the fast layout;
    with ``pre_relu``, the last layer's input to its ReLU (H = relu of it), for the warm-up loss."""
    n, _, h, w = x.shape
    cells = (h // 4) * (w // 4)
    windows = F.unfold(x, 8, padding=2, stride=4).transpose(1, 2).reshape(n * cells, 64)
    w1 = model.conv1.weight.view(32, 25)
    w1 = torch.cat([w1, w1.new_zeros(32, 1)], 1)[:, _conv1_row_taps()]  # [32, 4a, 4b, 40]
    cell_max = _Conv1Pool.apply(windows, w1.permute(1, 3, 2, 0).reshape(4, 40, 128))
    l1 = torch.relu(cell_max.view(n, cells, 32) + model.conv1.bias)
    l1 = l1.view(n, h // 4, w // 4, 32).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
    l2 = model.pool2(torch.relu(F.conv2d(l1, model.conv2.weight, model.conv2.bias, padding=2)))
    l3 = torch.relu(_transposed_as_subpixel(l2, model.deconv1))
    z = _transposed_as_subpixel(torch.cat([l3, l1], 1), model.deconv2)
    return z if pre_relu else torch.relu(z)


class TrainView(nn.Module):
    """FollowerNet seen through :func:`train_forward` (a module, so DDP can wrap it); it owns no
    parameters of its own: ``net``'s are the ones trained, saved and exported."""

    def __init__(self, net: FollowerNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor, pre_relu: bool = False) -> torch.Tensor:
        return train_forward(self.net, x, pre_relu=pre_relu)
