"""The segmentation network of the paper, exactly Table I.

conv 5x5 1->32, ReLU, maxpool 4; conv 5x5 32->64, ReLU, maxpool 2; transposed conv 3x3 64->32
stride 2, ReLU; concatenate with the layer-1 output (after its pooling, 32 channels at 1/4
resolution); transposed conv 5x5 64->1 stride 4, ReLU. 'Same' padding for the convolutions; the
transposed-convolution paddings make a 72x96 input give a 72x96 heatmap (H, W multiples of 8).
"""

from __future__ import annotations

import torch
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
