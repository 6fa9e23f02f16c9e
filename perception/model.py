"""BerryNet: a small centre-heatmap detector (CenterNet-style) for round fruit on a CPU.

Why this design (see perception/weights/MODEL_CARD.md): berries are small, round and roughly as wide
as tall, so a box is well described by a centre and a size; a heatmap head at stride 4 finds centres
2-3 px apart without anchors or NMS, and depthwise-separable convolutions keep it fast on two cores.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

STRIDE = 4
NUM_CLASSES = 2
MAX_LOG_SIZE = 6.0
"""Predicted log sizes (in stride cells) are clamped to this before ``exp``: no box beyond ~400 cells."""


class ConvBN(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1, act: bool = True) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class SepConv(nn.Sequential):
    """Depthwise 3x3 then pointwise 1x1 (MobileNet block)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__(ConvBN(cin, cin, 3, stride, groups=cin), ConvBN(cin, cout, 1))


class BerryNet(nn.Module):
    def __init__(self, width: int = 48, channels: tuple[int, int, int, int, int] = (16, 24, 48, 80, 128)) -> None:
        """``channels``: the stem's and stages' widths (strides 2 to 32); ``width``: the pyramid's and head's."""
        super().__init__()
        self.layers = {"width": width, "channels": list(channels)}
        """The sizes, stored with the weights (``perception.train.save_weights``) so any file rebuilds its net."""
        c2, c4, c8, c16, c32 = channels
        self.stem = ConvBN(3, c2, 3, 2)  # /2
        self.s4 = nn.Sequential(SepConv(c2, c4, 2), SepConv(c4, c4))  # /4
        self.s8 = nn.Sequential(SepConv(c4, c8, 2), SepConv(c8, c8))  # /8
        self.s16 = nn.Sequential(SepConv(c8, c16, 2), SepConv(c16, c16), SepConv(c16, c16))  # /16
        self.s32 = nn.Sequential(SepConv(c16, c32, 2), SepConv(c32, c32))  # /32
        self.lat32 = ConvBN(c32, width, 1)
        self.lat16 = ConvBN(c16, width, 1)
        self.lat8 = ConvBN(c8, width, 1)
        self.lat4 = ConvBN(c4, width, 1)
        self.fuse16 = SepConv(width, width)
        self.fuse8 = SepConv(width, width)
        self.fuse4 = SepConv(width, width)
        self.head = SepConv(width, width)
        self.heatmap = nn.Conv2d(width, NUM_CLASSES, 1)
        self.size = nn.Conv2d(width, 2, 1)  # log(w / STRIDE), log(h / STRIDE)
        self.offset = nn.Conv2d(width, 2, 1)  # sub-cell centre offset, in cells
        assert self.heatmap.bias is not None
        nn.init.constant_(self.heatmap.bias, -2.19)  # start at p = 0.1, as CenterNet does

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: (B, 3, H, W) floats in [0, 1], H and W multiples of ``STRIDE``. Returns heatmap logits, size, offset
        at H/4. Each stage halves the map, rounding up, so a coarser map upsampled to the finer one's size is the
        coarser one's cells each repeated twice (a 240-row input: 8 rows at stride 32 to 15 at stride 16)."""
        c4 = self.s4(self.stem(x))
        c8 = self.s8(c4)
        c16 = self.s16(c8)
        c32 = self.s32(c16)
        p = self.lat32(c32)
        p = self.fuse16(F.interpolate(p, size=c16.shape[-2:], mode="nearest") + self.lat16(c16))
        p = self.fuse8(F.interpolate(p, size=c8.shape[-2:], mode="nearest") + self.lat8(c8))
        p = self.fuse4(F.interpolate(p, size=c4.shape[-2:], mode="nearest") + self.lat4(c4))
        f = self.head(p)
        return self.heatmap(f), self.size(f), self.offset(f)


ARCHITECTURES: dict[str, dict] = {
    "small": {"width": 48, "channels": (16, 24, 48, 80, 128)},
    "medium": {"width": 48, "channels": (16, 24, 64, 192, 320)},
    "wide": {"width": 48, "channels": (16, 32, 96, 192, 320)},
}
"""Named sizes for training from scratch. "medium" widens the coarse stages (strides 16 and 32), where the feature
maps are small: four times the parameters of "small" at a fraction of the cost. "wide" also widens strides 4 and 8,
which costs more at 640x480 (see the model card)."""


def build_model(arch: str = "small") -> BerryNet:
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown BerryNet architecture {arch!r}; choose one of: {', '.join(ARCHITECTURES)}")
    return BerryNet(**ARCHITECTURES[arch])


def model_for(meta: dict) -> BerryNet:
    """The network a weights file was trained as: its stored sizes, else its architecture's name, else "small"
    (files from before sizes were stored)."""
    if "layers" in meta:
        return BerryNet(int(meta["layers"]["width"]), tuple(int(c) for c in meta["layers"]["channels"]))  # type: ignore[arg-type]
    return build_model(meta.get("arch", "small"))


def local_maxima(x: torch.Tensor) -> torch.Tensor:
    """Each cell's maximum over its 3x3 neighbourhood (cells beyond the edge left out): what
    ``F.max_pool2d(x, 3, 1, 1)`` gives, as two passes of shifted maxima. The same values; on this CPU 10 to 20
    times faster than torch's pooling for a heatmap (0.04 against 0.38 ms at 80x60 cells, 0.07 against 1.55 at
    160x120, channels-last as the frozen graph returns it)."""
    row = F.pad(x, (1, 1, 0, 0), value=float("-inf"))
    row = torch.maximum(torch.maximum(row[..., :-2], row[..., 2:]), x)
    col = F.pad(row, (0, 0, 1, 1), value=float("-inf"))
    return torch.maximum(torch.maximum(col[..., :-2, :], col[..., 2:, :]), row)


def decode(
    heat_logits: torch.Tensor, size: torch.Tensor, offset: torch.Tensor, threshold: float, top_k: int = 100
) -> list[torch.Tensor]:
    """Per image, a (N, 6) tensor of x1, y1, x2, y2 (input pixels), score, class."""
    heat = torch.sigmoid(heat_logits)
    peaks = (heat == local_maxima(heat)) & (heat >= threshold)
    out = []
    B, _, H, W = heat.shape
    for b in range(B):
        scores = torch.where(peaks[b], heat[b], torch.zeros_like(heat[b])).reshape(-1)
        k = min(top_k, int((scores > 0).sum()))
        if k == 0:
            out.append(torch.zeros((0, 6)))
            continue
        top, idx = torch.topk(scores, k)
        cls = idx // (H * W)
        cell = idx % (H * W)
        ys, xs = (cell // W).float(), (cell % W).float()
        ox, oy = offset[b, 0].reshape(-1)[cell], offset[b, 1].reshape(-1)[cell]
        w = torch.exp(size[b, 0].reshape(-1)[cell].clamp(max=MAX_LOG_SIZE)) * STRIDE
        h = torch.exp(size[b, 1].reshape(-1)[cell].clamp(max=MAX_LOG_SIZE)) * STRIDE
        cx, cy = (xs + ox) * STRIDE, (ys + oy) * STRIDE
        out.append(torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, top, cls.float()], dim=1))
    return out


def focal_loss(heat_logits: torch.Tensor, target: torch.Tensor, neg_weight: torch.Tensor | None = None) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss against Gaussian-splatted targets. ``neg_weight`` (B, H, W), if
    given, scales the penalty for firing away from a centre (0 in ignore regions)."""
    pred = torch.sigmoid(heat_logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    if neg_weight is not None:
        neg = neg * neg_weight.unsqueeze(1)
    pos_loss = torch.log(pred) * (1 - pred) ** 2 * pos
    neg_loss = torch.log(1 - pred) * pred**2 * (1 - target) ** 4 * neg
    n = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / n


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Fold each BatchNorm into the convolution before it (for faster inference)."""
    for module in model.modules():
        if isinstance(module, ConvBN) and isinstance(module[1], nn.BatchNorm2d):
            conv, bn = module[0], module[1]
            assert isinstance(conv, nn.Conv2d) and bn.running_var is not None and bn.running_mean is not None
            std = torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(
                conv.in_channels, conv.out_channels, conv.kernel_size[0], conv.stride[0], conv.kernel_size[0] // 2,
                groups=conv.groups, bias=True,
            )  # fmt: skip
            fused.weight.data = conv.weight * (bn.weight / std).reshape(-1, 1, 1, 1)
            assert fused.bias is not None
            fused.bias.data = bn.bias - bn.running_mean * bn.weight / std
            module[0] = fused
            module[1] = nn.Identity()
    return model
