"""The RGB encoder: a full-resolution ResNet-style feature map, F features per pixel.

Follows the original code's encoder (a 3x3 conv stem, ResNet-18 ``layer1`` twice, a 1x1 output
conv): no down-sampling, a receptive field of 19 pixels. Deviations: no ImageNet pre-training (no
weights can be downloaded here; the paper's unsupervised claim does not need them) and a
configurable width (64 in the paper, 32 by default for CPU speed).
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from recon.model.precision import compute_dtype

# ImageNet statistics: the original encoder is a torchvision ResNet stage and normalises this way.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """ResNet basic block at constant width and resolution: (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        return torch.relu(x + self.bn2(self.conv2(y)))


class Encoder(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> unit-norm features (B, F, H, W), float32.

    ``shared_blocks`` reuses the first two-block stage as the second (the original code sets
    ``layer2 = resnet.layer1``, sharing weights); otherwise the second stage has its own weights.
    ``precision`` (``recon.model.precision``): ``bfloat16`` runs the convolutions under bf16 autocast on CPU
    (features within cosine 0.99998 of float32; faster only where the CPU has native bf16), ``auto`` does so
    only on such a CPU.
    """

    def __init__(self, feature_dim: int = 32, width: int = 32, shared_blocks: bool = True, precision: str = "auto"):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU())
        self.stage1 = nn.Sequential(BasicBlock(width), BasicBlock(width))
        self.stage2 = self.stage1 if shared_blocks else nn.Sequential(BasicBlock(width), BasicBlock(width))
        self.head = nn.Conv2d(width, feature_dim, 1)
        self.precision = precision
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        # channels_last: oneDNN's fastest convolution layout on CPU (about 1.3x here).
        self.to(memory_format=torch.channels_last)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = ((rgb - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        use_bf16 = x.device.type == "cpu" and compute_dtype(self.precision, x.device) == torch.bfloat16
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
            x = self.stage2(self.stage1(self.stem(x)))
            x = self.head(x)
        # Normalise in float32: cosine similarities downstream need the precision.
        return nn.functional.normalize(x.float(), dim=1).contiguous()

    def fold_batchnorm(self) -> Encoder:
        """A copy for inference with each BatchNorm folded into the convolution before it (its running statistics):
        the same features to float rounding, fewer passes over the feature maps. This encoder is unchanged."""
        folded = copy.deepcopy(self).eval()
        folded.stem[0], folded.stem[1] = fuse_conv_bn_eval(folded.stem[0], folded.stem[1]), nn.Identity()
        blocks = {id(b): b for b in (*folded.stage1, *folded.stage2)}  # stage2 may be stage1 (shared weights)
        for block in blocks.values():
            block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), nn.Identity()
            block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), nn.Identity()
        return folded.to(memory_format=torch.channels_last)
