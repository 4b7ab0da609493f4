"""Net configuration: one frozen dataclass that rebuilds every net (stored in checkpoints as a dict)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from dimde_infer.errors import DimdeError
from dimde_infer.iebins import IEBinsConfig

ENCODERS = ("resnet18", "mobile")
PRESETS = ("cpu", "paper")
LEGACY_POSE_SCALE = 0.01


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the static, dynamic, IEBins and pose nets; depths in metres of the model's scale.

    The defaults are the "cpu" preset (light enough for a 2-core CPU and a Jetson).
    Decoder channel tuples list the five decoder levels from full resolution (stride 1) to stride 16.
    """

    # static depth net (Paper Sec. 3.1: U-Net encoder-decoder, Monodepth2-style)
    encoder: str = "mobile"
    encoder_width: float = 1.0
    decoder_channels: tuple[int, ...] = (16, 16, 32, 48, 96)
    # False: scale-0 disparity as 2x2 sub-pixels of the stride-2 level (no full-resolution feature
    # map; ~3x cheaper on CPU); True: Monodepth2's full-resolution last level (both nets)
    full_res_decoder: bool = False
    # dynamic depth net (Paper Sec. 3.1.1: D_dyn = Theta_dyn(M_dyn * I_r) with flow channels)
    dynamic_encoder: str = "mobile"
    dynamic_encoder_width: float = 0.5
    dynamic_decoder_channels: tuple[int, ...] = (8, 12, 16, 32, 64)
    # pose net (Monodepth2-style; two frames stacked on channels)
    pose_encoder: str = "mobile"
    pose_encoder_width: float = 0.5
    pose_channels: int = 64
    # pose output scales (Monodepth2 uses 0.01 for both): rotation in radians per unit of raw output;
    # translation larger so the pose net can reach the depth scale set by `init_depth` early, instead
    # of the depth net shrinking to meet a tiny translation (the 1,000-step model settled at a median
    # depth of ~0.4 m, pinning near pixels at d_min and the far centre at d_max)
    pose_rotation_scale: float = 0.01
    pose_translation_scale: float = 0.1
    # IEBins head (Paper Sec. 3.2; docs/ARCHITECTURE.md "IEBins rule")
    n_bins: int = 16
    d_min: float = 0.1
    d_max: float = 100.0
    # depth (model units, metres of the model's scale) every pixel starts at: the disparity heads'
    # bias is set to its sigmoid logit. 3.16 m is the geometric middle of [d_min, d_max], so a scene
    # spanning 30x either side of its median fits; there the sigmoid works like exp (log-depth).
    init_depth: float = 3.16
    iebins_stride: int = 8
    context_channels: int = 64
    hidden_channels: int = 32
    bin_channels: int = 16
    gru_input_channels: int = 32
    default_iterations: int = 5
    kappa: float = 3.0
    init_width_ratio: float = 1.0
    min_width_ratio: float = 0.02
    # motion channels: (u / flow_scale, v / flow_scale, mask), u, v in pixels of the net size
    flow_scale: float = 10.0
    # net input size (pixels), both divisible by 32
    height: int = 192
    width: int = 640

    def __post_init__(self) -> None:
        """Check names and sizes; raise DimdeError with a one-line message on a bad value."""
        for name in ("encoder", "dynamic_encoder", "pose_encoder"):
            if getattr(self, name) not in ENCODERS:
                raise DimdeError(f"model config: {name} must be one of {ENCODERS}, got {getattr(self, name)!r}")
        for name in ("encoder_width", "dynamic_encoder_width", "pose_encoder_width"):
            if not 0.1 <= float(getattr(self, name)) <= 4.0:
                raise DimdeError(f"model config: {name} must be in [0.1, 4], got {getattr(self, name)}")
        for name in ("decoder_channels", "dynamic_decoder_channels"):
            chans = getattr(self, name)
            if len(chans) != 5 or any(int(c) < 1 for c in chans):
                raise DimdeError(f"model config: {name} needs 5 positive channel counts, got {chans}")
        if self.iebins_stride not in (4, 8):
            raise DimdeError(f"model config: iebins_stride must be 4 or 8, got {self.iebins_stride}")
        if not 0 < self.d_min < self.d_max:
            raise DimdeError(f"model config: need 0 < d_min < d_max, got {self.d_min}, {self.d_max}")
        if not self.d_min < self.init_depth < self.d_max:
            raise DimdeError(f"model config: init_depth must be inside (d_min, d_max), got {self.init_depth}")
        if self.pose_rotation_scale <= 0 or self.pose_translation_scale <= 0:
            raise DimdeError("model config: pose output scales must be positive")
        if self.n_bins < 2:
            raise DimdeError(f"model config: n_bins must be at least 2, got {self.n_bins}")
        if self.height % 32 or self.width % 32 or self.height <= 0 or self.width <= 0:
            raise DimdeError(f"model config: height and width must be positive multiples of 32, "
                             f"got {self.height}x{self.width}")
        for name in ("context_channels", "hidden_channels", "bin_channels", "gru_input_channels", "pose_channels"):
            if int(getattr(self, name)) < 1:
                raise DimdeError(f"model config: {name} must be positive, got {getattr(self, name)}")
        if self.default_iterations < 0:
            raise DimdeError(f"model config: default_iterations must be >= 0, got {self.default_iterations}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists) for checkpoints and manifests."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        """Rebuild from a dict (e.g. a checkpoint's `config`); unknown keys are ignored."""
        if not isinstance(data, Mapping):
            raise DimdeError(f"model config: expected a mapping, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in known}
        # checkpoints written before the pose scales were fields used Monodepth2's 0.01 for both
        for old_key in ("pose_rotation_scale", "pose_translation_scale"):
            kwargs.setdefault(old_key, LEGACY_POSE_SCALE)
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise DimdeError(f"model config: bad value ({exc})") from None

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        """Named preset: "cpu" (light default) or "paper" (ResNet-18 static + dynamic, stride 4, hidden 128)."""
        if name == "cpu":
            return cls()
        if name == "paper":
            return cls(encoder="resnet18", encoder_width=1.0, decoder_channels=(16, 32, 64, 128, 256),
                       dynamic_encoder="resnet18", dynamic_encoder_width=1.0,
                       dynamic_decoder_channels=(16, 32, 64, 128, 256),
                       full_res_decoder=True,
                       pose_encoder="resnet18", pose_encoder_width=1.0, pose_channels=256,
                       iebins_stride=4, context_channels=128, hidden_channels=128, bin_channels=64,
                       gru_input_channels=192)
        raise DimdeError(f"unknown model preset {name!r} (choose from {', '.join(PRESETS)})")

    def init_disp(self) -> float:
        """Sigmoid disparity in (0, 1) that maps to `init_depth` (inverse of the Monodepth2 mapping)."""
        return (1.0 / self.init_depth - 1.0 / self.d_max) / (1.0 / self.d_min - 1.0 / self.d_max)

    def iebins_config(self) -> IEBinsConfig:
        """The NumPy-side bin arithmetic settings (dimde_infer.iebins.IEBinsConfig)."""
        return IEBinsConfig(n_bins=self.n_bins, d_min=self.d_min, d_max=self.d_max,
                            init_width_ratio=self.init_width_ratio, kappa=self.kappa,
                            min_width_ratio=self.min_width_ratio)

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
