"""DI-MDE training side: the PyTorch nets (static, dynamic, IEBins head, pose) and their configuration."""
from __future__ import annotations

from torch import nn

from .config import ModelConfig
from .decoder import DepthDecoder
from .dynamic_net import DynamicDepthNet
from .encoders import MobileEncoder, ResNetEncoder, build_encoder, load_encoder_weights
from .iebins_head import IEBinsStep, SepConvGRU, elastic_update, expectation, initial_bins, run_iebins
from .layers import ExportAdapter, disp_to_depth, pose_to_matrix
from .pose_net import PoseNet
from .static_net import StaticDepthNet

NET_NAMES = ("static_net", "dynamic_net", "iebins_head", "pose_net")


def build_models(cfg: ModelConfig) -> dict[str, nn.Module]:
    """All four nets for a config, keyed as in the checkpoint: static_net, dynamic_net, iebins_head, pose_net."""
    return {"static_net": StaticDepthNet(cfg), "dynamic_net": DynamicDepthNet(cfg),
            "iebins_head": IEBinsStep(cfg), "pose_net": PoseNet(cfg)}


__all__ = [
    "NET_NAMES", "DepthDecoder", "DynamicDepthNet", "ExportAdapter", "IEBinsStep", "MobileEncoder",
    "ModelConfig", "PoseNet", "ResNetEncoder", "SepConvGRU", "StaticDepthNet", "build_encoder",
    "build_models", "disp_to_depth", "elastic_update", "expectation", "initial_bins",
    "load_encoder_weights", "pose_to_matrix", "run_iebins",
]
