"""Feature-pyramid encoders (5 levels at strides 2, 4, 8, 16, 32): ResNet-18-style and MobileNetV2-style.

Module names follow the usual ResNet-18 / MobileNetV2 layouts, so a user's ImageNet state dict for
those layouts (at width 1) can be loaded with `load_encoder_weights`; nothing is downloaded.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from dimde_infer.errors import DimdeError

from .layers import ConvBNAct

# keys of classifier heads that a full ImageNet state dict carries and an encoder does not use
_IGNORED_PREFIXES = ("fc.", "classifier.", "features.18.")


def make_divisible(value: float, divisor: int = 8) -> int:
    """Round a channel count to the nearest multiple of divisor (never below 90 % of value)."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity or 1x1 projection shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU()
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, in_ch, H, W] -> [B, out_ch, H / stride, W / stride]."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetEncoder(nn.Module):
    """ResNet-18-style encoder; `channels` = (64, 64, 128, 256, 512) x width at strides 2..32."""

    def __init__(self, in_channels: int = 3, width: float = 1.0) -> None:
        super().__init__()
        c = [make_divisible(64 * width), make_divisible(64 * width), make_divisible(128 * width),
             make_divisible(256 * width), make_divisible(512 * width)]
        self.channels: tuple[int, ...] = tuple(c)
        self.conv1 = nn.Conv2d(in_channels, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[1], 1), BasicBlock(c[1], c[1], 1))
        self.layer2 = nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2], 1))
        self.layer3 = nn.Sequential(BasicBlock(c[2], c[3], 2), BasicBlock(c[3], c[3], 1))
        self.layer4 = nn.Sequential(BasicBlock(c[3], c[4], 2), BasicBlock(c[4], c[4], 1))
        _init_weights(self)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Image [B, in_ch, H, W] -> 5 feature maps at strides 2, 4, 8, 16, 32."""
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand (ReLU6), 3x3 depthwise (ReLU6), 1x1 linear project; residual if shapes match."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand: int) -> None:
        super().__init__()
        hidden = in_ch * expand
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(ConvBNAct(in_ch, hidden, kernel=1))
        layers += [ConvBNAct(hidden, hidden, kernel=3, stride=stride, groups=hidden),
                   nn.Conv2d(hidden, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch)]
        self.conv = nn.Sequential(*layers)
        self.use_residual = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, in_ch, H, W] -> [B, out_ch, H / stride, W / stride]."""
        out = self.conv(x)
        return x + out if self.use_residual else out


# (expansion t, channels c, repeats n, first stride s), MobileNetV2 Table 2; the last two rows end
# at strides 16 and 32.
_MOBILE_SETTINGS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
                    (6, 160, 3, 2), (6, 320, 1, 1))
# index into `features` after which each pyramid level (strides 2, 4, 8, 16, 32) is taken
_MOBILE_TAPS = (1, 3, 6, 13, 17)


class MobileEncoder(nn.Module):
    """Depthwise-separable MobileNetV2-style encoder; `channels` = (16, 24, 32, 96, 320) x width."""

    def __init__(self, in_channels: int = 3, width: float = 1.0) -> None:
        super().__init__()
        stem = make_divisible(32 * width)
        blocks: list[nn.Module] = [ConvBNAct(in_channels, stem, kernel=3, stride=2)]
        ch = stem
        for t, c, n, s in _MOBILE_SETTINGS:
            out = make_divisible(c * width)
            for i in range(n):
                blocks.append(InvertedResidual(ch, out, s if i == 0 else 1, t))
                ch = out
        self.features = nn.Sequential(*blocks)
        self.channels: tuple[int, ...] = tuple(self._tap_channels())
        _init_weights(self)

    def _tap_channels(self) -> list[int]:
        """Output channels of the five tapped blocks."""
        return [_out_channels(self.features[i]) for i in _MOBILE_TAPS]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Image [B, in_ch, H, W] -> 5 feature maps at strides 2, 4, 8, 16, 32."""
        feats: list[torch.Tensor] = []
        for i, block in enumerate(self.features):
            x = block(x)
            if i in _MOBILE_TAPS:
                feats.append(x)
        return feats


def _out_channels(block: nn.Module) -> int:
    """Output channels of the last conv/BN in a block."""
    last = [m for m in block.modules() if isinstance(m, nn.BatchNorm2d)][-1]
    return int(last.num_features)


def _init_weights(module: nn.Module) -> None:
    """Kaiming-normal convs, unit BN (training from scratch: no pretrained weights are downloaded)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def build_encoder(name: str, in_channels: int, width: float) -> nn.Module:
    """Encoder by name ("resnet18" | "mobile") with `in_channels` input planes and a width multiplier."""
    if name == "resnet18":
        return ResNetEncoder(in_channels, width)
    if name == "mobile":
        return MobileEncoder(in_channels, width)
    raise DimdeError(f"unknown encoder {name!r} (choose resnet18 or mobile)")


def load_encoder_weights(encoder: nn.Module, path: str | os.PathLike) -> int:
    """Load a user's state-dict file into an encoder; return the number of tensors loaded.

    Classifier keys are ignored; a first conv trained on 3 planes is tiled onto 6-plane inputs
    (two stacked frames) and divided by 2. Any other missing key or shape mismatch raises DimdeError.
    """
    path = Path(path)
    if not path.is_file():
        raise DimdeError(f"encoder weights file not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user error
        raise DimdeError(f"cannot read encoder weights {path}: {exc}".splitlines()[0]) from None
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        data = data["state_dict"]
    if not isinstance(data, dict) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise DimdeError(f"encoder weights {path} is not a state dict of tensors")
    own = encoder.state_dict()
    loaded = {k: v for k, v in data.items() if not k.startswith(_IGNORED_PREFIXES)}
    for key in own:  # older files carry no BN step counters
        if key.endswith("num_batches_tracked") and key not in loaded:
            loaded[key] = own[key]
    missing = sorted(set(own) - set(loaded))
    unexpected = sorted(set(loaded) - set(own))
    if missing or unexpected:
        first = (missing or unexpected)[0]
        raise DimdeError(f"encoder weights {path} do not fit this encoder: {len(missing)} missing, "
                         f"{len(unexpected)} unexpected keys (first: {first})")
    for key, value in loaded.items():
        loaded[key] = _fit_tensor(key, value, own[key], path)
    encoder.load_state_dict(loaded, strict=True)
    return len(loaded)


def _fit_tensor(key: str, value: torch.Tensor, target: torch.Tensor, path: Path) -> torch.Tensor:
    """Return value reshaped to target (3 -> k*3 input planes by tiling); DimdeError otherwise."""
    if value.shape == target.shape:
        return value.to(target.dtype)
    if (value.dim() == 4 and target.dim() == 4 and value.shape[1] == 3 and target.shape[1] % 3 == 0
            and value.shape[0] == target.shape[0] and value.shape[2:] == target.shape[2:]):
        reps = target.shape[1] // 3
        return (value.repeat(1, reps, 1, 1) / reps).to(target.dtype)
    raise DimdeError(f"encoder weights {path}: {key} has shape {tuple(value.shape)}, "
                     f"this encoder needs {tuple(target.shape)}")
