"""Neural-network building blocks (Flax NNX): MLPs, attention, 3D deformable attention, the fusion 3D U-Net,
SnowflakeNet's SPD, ResNetFC, 2D encoders and DINOv2 ViT-S/14 with its PyTorch state-dict converter."""

from __future__ import annotations

from gem3d_jax.nn.attention import AttentionBlock, MultiHeadAttention, masked_softmax
from gem3d_jax.nn.deformable import ContinuousPositionBias, DeformableCrossAttention3D, log_spaced
from gem3d_jax.nn.dinov2 import (
    DinoV2ViTS14,
    imagenet_normalize,
    load_dinov2_file,
    load_dinov2_state_dict,
    read_state_dict,
)
from gem3d_jax.nn.encoders2d import DinoV2Encoder, SmallCNN
from gem3d_jax.nn.layers import MLP, MLP_Res, MLPRes, activation, count_params, group_norm, pe_dim, positional_encoding
from gem3d_jax.nn.resnetfc import ResnetBlockFC, ResNetFC
from gem3d_jax.nn.spd import SPD, SkipTransformer, knn_indices
from gem3d_jax.nn.unet3d import ConvBlock3D, UNet3D

__all__ = [
    "MLP", "MLPRes", "MLP_Res", "activation", "group_norm", "positional_encoding", "pe_dim", "count_params",
    "MultiHeadAttention", "AttentionBlock", "masked_softmax",
    "DeformableCrossAttention3D", "ContinuousPositionBias", "log_spaced",
    "UNet3D", "ConvBlock3D",
    "SPD", "SkipTransformer", "knn_indices",
    "ResNetFC", "ResnetBlockFC",
    "SmallCNN", "DinoV2Encoder",
    "DinoV2ViTS14", "load_dinov2_state_dict", "load_dinov2_file", "read_state_dict", "imagenet_normalize",
]
