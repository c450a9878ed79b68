"""The image encoder of ResNet-T: a FiLM-conditioned ResNet-18 trunk and a spatial-softmax readout.

Same layout as LIBERO's ``ResnetEncoder`` with ``remove_layer_num=4``: the ResNet-18 stem
(7x7/2 conv, BN, ReLU, 3x3/2 max-pool), ``layer1`` and ``layer2`` (two BasicBlocks each), a FiLM
layer after every BasicBlock, then ``SpatialProjection`` (spatial softmax with embed/2 keypoints and a
linear map to the embedding size). Written here because torchvision is not a dependency.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block (He et al. 2016), with a 1x1 projection when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + self.shortcut(x))


class FiLM(nn.Module):
    """Feature-wise linear modulation ``h <- (1 + gamma) h + beta``, gamma and beta linear in a condition.

    The ``1 +`` keeps a freshly initialised layer close to the identity, as in LIBERO.
    """

    def __init__(self, condition_dim: int, channels: int):
        super().__init__()
        self.channels = channels
        self.proj = nn.Linear(condition_dim, 2 * channels)

    def forward(self, h: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        # LIBERO splits the projection as [beta, gamma]; kept so the parameter layout matches.
        beta, gamma = self.proj(condition).view(-1, 2 * self.channels, 1, 1).split(self.channels, dim=1)
        return (1 + gamma) * h + beta


class SpatialSoftmax(nn.Module):
    """Expected 2-D image coordinates of ``num_keypoints`` soft-argmax heat maps (Levine et al. 2016).

    A 1x1 conv first maps the channels to the keypoint maps (skipped when they already match, as in
    LIBERO). Output: ``(B, 2 * num_keypoints)`` laid out ``[x_1..x_K, y_1..y_K]`` in [-1, 1], with
    LIBERO's grid: ``meshgrid(linspace(W), linspace(H))`` in ``ij`` indexing, flattened against the
    row-major ``(H, W)`` map, so on a square map "x" is the ROW coordinate and "y" the column.
    Following that convention lets LIBERO's weights load unchanged (``models.libero_compat``).
    """

    def __init__(self, in_channels: int, height: int, width: int, num_keypoints: int):
        super().__init__()
        self.keypoint_conv: nn.Module = (
            nn.Identity() if num_keypoints == in_channels else nn.Conv2d(in_channels, num_keypoints, 1)
        )
        self.num_keypoints = num_keypoints
        pos_x, pos_y = torch.meshgrid(
            torch.linspace(-1, 1, width), torch.linspace(-1, 1, height), indexing="ij"
        )
        self.register_buffer("pos_x", pos_x.reshape(1, 1, height * width), persistent=False)
        self.register_buffer("pos_y", pos_y.reshape(1, 1, height * width), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.keypoint_conv(x).flatten(2)  # (B, K, H*W)
        attention = maps.softmax(dim=-1)
        kx = (attention * self.pos_x).sum(-1)
        ky = (attention * self.pos_y).sum(-1)
        return torch.cat([kx, ky], dim=1)


class FiLMResNetEncoder(nn.Module):
    """One camera's encoder: image ``(B, 3, H, W)`` in [0, 1] + condition ``(B, C)`` -> ``(B, out_dim)``.

    ``widths`` are the channels of the stem/layer1 and of layer2 (ResNet-18: 64, 128).
    ``condition_dim=0`` turns FiLM off (the "none" language fusion of LIBERO).
    """

    def __init__(
        self,
        image_size: int,
        out_dim: int,
        condition_dim: int,
        widths: tuple[int, int] = (64, 128),
        in_channels: int = 3,
    ):
        super().__init__()
        w1, w2 = widths
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w1, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(w1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        self.blocks = nn.ModuleList(
            [BasicBlock(w1, w1), BasicBlock(w1, w1), BasicBlock(w1, w2, stride=2), BasicBlock(w2, w2)]
        )
        self.films = nn.ModuleList(
            [FiLM(condition_dim, block.bn2.num_features) for block in self.blocks]
            if condition_dim > 0
            else []
        )
        # Every stride-2 stage maps n -> ceil(n / 2): stem conv, max-pool, layer2.
        feature_size = image_size
        for _ in range(3):
            feature_size = (feature_size + 1) // 2
        self.feature_shape = (w2, feature_size, feature_size)
        num_keypoints = out_dim // 2
        self.spatial_softmax = SpatialSoftmax(w2, feature_size, feature_size, num_keypoints)
        self.projection = nn.Linear(2 * num_keypoints, out_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's ResNet initialisation of the ResNet layers (what LIBERO trains from, since
        # it is not pretrained); the keypoint conv, FiLM and projection keep PyTorch's defaults there.
        for module in [*self.stem.modules(), *self.blocks.modules()]:
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def features(self, image: torch.Tensor, condition: torch.Tensor | None) -> torch.Tensor:
        """The FiLM-modulated layer2 feature map ``(B, w2, h, w)``."""
        h = self.stem(image)
        for index, block in enumerate(self.blocks):
            h = block(h)
            if self.films:
                h = self.films[index](h, condition)
        return h

    def forward(self, image: torch.Tensor, condition: torch.Tensor | None = None) -> torch.Tensor:
        if self.films and condition is None:
            raise ValueError("this encoder uses FiLM: pass the task embedding as `condition`")
        return self.projection(self.spatial_softmax(self.features(image, condition)))
