"""Image trunk and neck: a torchvision ResNet (optionally with modulated deformable 3x3
convolutions) and torchvision's feature pyramid over C3-C5 plus extra strided levels.

Pretrained weights come only from a file the caller names (:func:`load_backbone_weights`):
a torchvision ResNet state dict, or an mmdet-style checkpoint (``state_dict`` / ``model``
holding ``backbone.`` / ``img_backbone.`` prefixed keys, deformable layers as
``layer3.0.conv2.weight`` + ``layer3.0.conv2.conv_offset.{weight,bias}`` — the layout of the
FCOS3D checkpoint that the QuadricFormer and GaussianFormer releases start from). Loading
reports matched / missing / unexpected / wrongly shaped keys and fails when fewer than a given
share of the trunk's tensors matched, so a file with foreign keys never silently leaves the
trunk random.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torchvision.ops import FeaturePyramidNetwork, FrozenBatchNorm2d, deform_conv2d
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock

from .config import BackboneConfig, NeckConfig

log = logging.getLogger("quadtk.model")

_RESNETS = {18: "resnet18", 34: "resnet34", 50: "resnet50", 101: "resnet101"}
_PREFIXES = ("module.", "img_backbone.", "backbone.")


class WeightsError(ValueError):
    """A weights file that cannot be read or does not fit the trunk; the message is one line."""


class ModulatedDeformConv2d(nn.Module):
    """A 3x3 modulated deformable convolution (DCNv2) on :func:`torchvision.ops.deform_conv2d`.

    ``conv_offset`` predicts, per output position, 2 offsets and 1 modulation per kernel tap
    (``3 * k * k`` channels, zero-initialised so that the layer starts as a plain convolution):
    the first two thirds of its channels are the offsets, the last third goes through a
    sigmoid into the modulation (the channel layout of mmcv's ``ModulatedDeformConv2dPack``,
    so the parameters of checkpoints trained with it load unchanged).
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        k = conv.kernel_size
        self.stride, self.padding, self.dilation = conv.stride, conv.padding, conv.dilation
        self.weight = nn.Parameter(conv.weight.detach().clone())
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().clone())
        self.conv_offset = nn.Conv2d(conv.in_channels, 3 * k[0] * k[1], k, conv.stride, conv.padding, conv.dilation)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        o = self.conv_offset(x)
        n = o.shape[1] // 3
        offset, mask = o[:, : 2 * n], torch.sigmoid(o[:, 2 * n :])
        return deform_conv2d(x, offset, self.weight, self.bias, self.stride, self.padding, self.dilation, mask)


def _freeze_bn(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm2d below ``module`` by a FrozenBatchNorm2d with its statistics."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            frozen = FrozenBatchNorm2d(child.num_features, eps=child.eps)
            frozen.weight.copy_(child.weight.detach())
            frozen.bias.copy_(child.bias.detach())
            frozen.running_mean.copy_(child.running_mean)
            frozen.running_var.copy_(child.running_var)
            setattr(module, name, frozen)
        else:
            _freeze_bn(child)
    return module


class ResNetBackbone(nn.Module):
    """torchvision ResNet trunk returning C3, C4, C5 (strides 8, 16, 32).

    Input ``(M, 3, H, W)`` (normalised images); output a list of 3 maps
    ``(M, c_l, H / s_l, W / s_l)``; :attr:`out_channels` lists ``c_l``.
    """

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        net = getattr(torchvision.models, _RESNETS[cfg.depth])(weights=None)
        for stage in cfg.dcn_stages:
            for block in getattr(net, f"layer{stage}"):
                block.conv2 = ModulatedDeformConv2d(block.conv2)
        if cfg.frozen_bn:
            _freeze_bn(net)
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4
        width = 512 if cfg.depth >= 50 else 128
        self.out_channels = [width, width * 2, width * 4]
        self._freeze_stages()

    def _frozen_modules(self) -> list[nn.Module]:
        if self.cfg.frozen_stages < 1:
            return []
        return [self.conv1, self.bn1] + [getattr(self, f"layer{i}") for i in range(1, self.cfg.frozen_stages + 1)]

    def _freeze_stages(self) -> None:
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        for m in self._frozen_modules():  # frozen stages keep their batch-norm statistics
            m.eval()
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c3, c4, c5]


class _ExtraLevels(ExtraFPNBlock):
    """``n`` further levels: stride-2 3x3 convolutions on the last pyramid output (ReLU between)."""

    def __init__(self, channels: int, n: int):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(channels, channels, 3, stride=2, padding=1) for _ in range(n))

    def forward(self, results, x, names):
        last = results[-1]
        for i, conv in enumerate(self.convs):
            last = conv(F.relu(last) if i else last)
            results.append(last)
            names.append(f"p{6 + i}")
        return results, names


class Neck(nn.Module):
    """torchvision's :class:`FeaturePyramidNetwork` on C3-C5 plus ``extra_levels`` levels.

    Output: ``3 + extra_levels`` maps of ``channels`` channels, strides 8, 16, 32, 64, ...
    """

    def __init__(self, in_channels: list[int], cfg: NeckConfig):
        super().__init__()
        extra = _ExtraLevels(cfg.channels, cfg.extra_levels) if cfg.extra_levels else None
        self.fpn = FeaturePyramidNetwork(in_channels, cfg.channels, extra_blocks=extra)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        out = self.fpn(OrderedDict((f"c{i + 3}", f) for i, f in enumerate(feats)))
        return list(out.values())


# ---------------------------------------------------------------------------------------
# weights files
# ---------------------------------------------------------------------------------------


@dataclass
class LoadReport:
    """What :func:`load_backbone_weights` found: key names by outcome."""

    path: str
    matched: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)

    @property
    def share(self) -> float:
        total = len(self.matched) + len(self.missing) + len(self.mismatched)
        return len(self.matched) / total if total else 0.0

    def __str__(self) -> str:
        return (f"{self.path}: {len(self.matched)} backbone tensors matched ({self.share:.0%}), "
                f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                f"{len(self.mismatched)} with another shape")


def read_state_dict(path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.pth``/``.pt``/``.ckpt`` (read with ``weights_only=True``) or
    ``.safetensors`` file, unwrapped from a ``state_dict`` / ``model`` entry if there is one."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"{p}: weights file not found")
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            data = load_file(str(p))
        else:
            data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to unpickle is a bad file
        msg = " ".join(str(e).split())[:200] or type(e).__name__
        raise WeightsError(f"{p}: cannot read weights ({type(e).__name__}: {msg})") from None
    for key in ("state_dict", "model"):
        if isinstance(data, dict) and isinstance(data.get(key), dict):
            data = data[key]
    if not isinstance(data, dict):
        raise WeightsError(f"{p}: no state dict in the file (found {type(data).__name__})")
    return {k: v for k, v in data.items() if isinstance(k, str) and isinstance(v, torch.Tensor)}


def _strip(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for pre in _PREFIXES:
            if key.startswith(pre):
                key, changed = key[len(pre):], True
    return key


def load_backbone_weights(backbone: ResNetBackbone, path, min_match: float | None = None) -> LoadReport:
    """Load a trunk's weights from ``path`` (see the module docstring) into ``backbone``.

    Keys are matched after stripping ``module.`` / ``img_backbone.`` / ``backbone.``; keys of
    other parts (an mmdet checkpoint's neck and heads, torchvision's ``fc``) are counted as
    unexpected. ``num_batches_tracked`` counters are ignored.

    Raises:
        WeightsError: unreadable file, or fewer than ``min_match`` (default the config's) of the
            trunk's tensors found with the right shape.
    """
    min_match = backbone.cfg.min_match if min_match is None else min_match
    src = {}
    for k, v in read_state_dict(path).items():
        if not k.endswith("num_batches_tracked"):
            src.setdefault(_strip(k), v)
    own = {k: v for k, v in backbone.state_dict().items() if not k.endswith("num_batches_tracked")}
    report = LoadReport(str(path))
    take = {}
    for k, v in own.items():
        if k not in src:
            report.missing.append(k)
        elif tuple(src[k].shape) != tuple(v.shape):
            report.mismatched.append(k)
        else:
            report.matched.append(k)
            take[k] = src[k].to(v.dtype)
    report.unexpected = sorted(set(src) - set(own))
    if not report.matched or report.share < min_match:
        example = f"; e.g. file key {next(iter(src))!r}" if src else ""
        raise WeightsError(f"{report} — below the required {min_match:.0%}{example}; "
                           "is this a ResNet of the configured depth?")
    with torch.no_grad():
        backbone.load_state_dict(take, strict=False)
    log.info("%s", report)
    return report
