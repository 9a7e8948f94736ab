"""The image encoder of the image representations: ResNet-18 with GroupNorm and spatial softmax.

As in Diffusion Policy: torchvision's ``resnet18`` layout (BasicBlock, [2, 2, 2, 2]) with
every BatchNorm replaced by GroupNorm of ``channels // 16`` groups (batch statistics do
not survive EMA weights and batch-1 inference), the global average pool replaced by a
spatial softmax over learned keypoints, and a linear layer to a 64-d feature, trained
jointly with the denoiser.

Written here rather than imported from torchvision: the torchvision wheels on PyPI link
libtorch_cuda/libc10_cuda and fail to import beside the CPU-only torch wheel CI runs
("operator torchvision::nms does not exist"). The parameter names are torchvision's
(``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0`` ...), so its
convolution weights could load (``strict=False``: GroupNorm has no running statistics).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

BLOCKS = (2, 2, 2, 2)  # ResNet-18


def group_norm(channels: int) -> nn.GroupNorm:
    """Diffusion Policy's replacement of BatchNorm: one group per 16 channels."""
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock (two 3x3 convolutions and a shortcut), GroupNorm inside."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = group_norm(cout)
        self.downsample = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                         group_norm(cout))
                           if stride != 1 or cin != cout else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + (x if self.downsample is None else self.downsample(x)))


class ResNet18(nn.Module):
    """ResNet-18's convolutional trunk (no pool, no fc): (B, 3, H, W) -> (B, 8w, H/32, W/32)."""

    def __init__(self, width: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = group_norm(width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = width
        for i, n in enumerate(BLOCKS):
            cout = width * 2 ** i
            blocks = [BasicBlock(cin, cout, 1 if i == 0 else 2)]
            blocks += [BasicBlock(cout, cout) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = cout
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class SpatialSoftmax(nn.Module):
    """Feature map -> the expected (x, y) in [-1, 1] of ``keypoints`` learned heat maps."""

    def __init__(self, channels: int, keypoints: int = 32):
        super().__init__()
        self.net = nn.Conv2d(channels, keypoints, 1)
        self.keypoints = keypoints

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h = self.net(f)
        b, k, hh, ww = h.shape
        p = torch.softmax(h.reshape(b, k, hh * ww), -1)
        ys = torch.linspace(-1, 1, hh, device=f.device, dtype=f.dtype)
        xs = torch.linspace(-1, 1, ww, device=f.device, dtype=f.dtype)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)  # (HW, 2)
        return (p @ grid).reshape(b, 2 * k)


class ImageEncoder(nn.Module):
    """uint8 images (B, H, W, 3) -> features (B, out_dim)."""

    def __init__(self, out_dim: int = 64, width: int = 64, keypoints: int = 32):
        super().__init__()
        self.backbone = ResNet18(width)
        self.pool = SpatialSoftmax(self.backbone.out_channels, keypoints)
        self.fc = nn.Linear(2 * keypoints, out_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0  # to [-1, 1]
        return self.fc(self.pool(self.backbone(x)))


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None
                 ) -> torch.Tensor:
    """Each (B, H, W, 3) image shifted by up to ``pad`` px (edge padded), as DrQ / Diffusion
    Policy's random crop, without changing the size the encoder sees at inference."""
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    x = F.pad(images.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).tolist()
    out = torch.stack([x[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(off)])
    return out.permute(0, 2, 3, 1).to(images.dtype)


class ImageConditionedNet(nn.Module):
    """A denoiser conditioned on the low-dim observation and the image feature, jointly trained.

    ``condition`` runs the encoder once per observation; ``forward`` is the denoiser's, so
    the flow's Euler steps do not re-encode the image.
    """

    def __init__(self, denoiser: nn.Module, out_dim: int = 64, width: int = 64):
        super().__init__()
        self.encoder = ImageEncoder(out_dim, width)
        self.denoiser = denoiser

    def condition(self, obs: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        """(B, lowdim) and (B, H, W, 3) uint8 -> (B, lowdim + out_dim)."""
        if images is None:
            raise ValueError("an image policy needs images")
        return torch.cat([obs, self.encoder(images)], -1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.denoiser(x, t, cond)
