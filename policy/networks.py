"""The paper's network shape (Fig. 2): an LSTM fuses the depth stack; actor and critic heads read its feature.

Observation (one step): depth uint8 (k, H, W), oldest frame first, code 255 = the depth full scale
(see `RewardConfig.depth_full_scale_m`); velocity float32 (velocity_dim,) in m/s, route frame; target
float32 (target_dim,): the unit vector to the destination (2) or the distance to it in metres (1).
All scaling happens inside the networks, so the exported ONNX actor takes the raw observation:
depth / 255, velocity / velocity_scale_mps, target * target_scale.

The encoder runs each of the k frames through a per-frame encoder ("flat": the frame's pixels as a
vector; "conv": one stride-4 convolution), then an LSTM over the k frames; the feature is the LSTM's
final hidden state. The actor is stateless across env steps: the LSTM restarts on every k-frame stack,
as in the paper, so no recurrent state has to travel with the policy.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

EncoderKind = Literal["flat", "conv"]
ENCODER_KINDS: tuple[EncoderKind, ...] = ("flat", "conv")
_CONV_CHANNELS = 8
_CONV_STRIDE = 4


class DepthLSTMEncoder(nn.Module):
    """(B, k, H, W) uint8 depth stacks -> (B, lstm_hidden) features."""

    def __init__(self, stack_k: int, height_px: int, width_px: int, encoder: EncoderKind, lstm_hidden: int) -> None:
        super().__init__()
        if encoder not in ENCODER_KINDS:
            raise ValueError(f"encoder = {encoder!r}: use one of {', '.join(ENCODER_KINDS)}")
        self.stack_k, self.height_px, self.width_px = stack_k, height_px, width_px
        if encoder == "conv":
            if height_px < _CONV_STRIDE or width_px < _CONV_STRIDE:
                raise ValueError(f"encoder 'conv' needs frames of at least {_CONV_STRIDE} px a side, got "
                                 f"{width_px}x{height_px}")
            # One strided conv: 16x fewer positions, 8 channels -> half the flat input, and little compute.
            self.frame = nn.Sequential(nn.Conv2d(1, _CONV_CHANNELS, _CONV_STRIDE, stride=_CONV_STRIDE), nn.ReLU(),
                                       nn.Flatten())
            frame_features = _CONV_CHANNELS * (height_px // _CONV_STRIDE) * (width_px // _CONV_STRIDE)
        else:
            self.frame = nn.Flatten()
            frame_features = height_px * width_px
        self.lstm = nn.LSTM(frame_features, lstm_hidden, batch_first=True)
        self.out_dim = lstm_hidden

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        batch = depth.shape[0]
        frames = depth.to(torch.float32).mul(1.0 / 255.0)
        frames = frames.reshape(batch * self.stack_k, 1, self.height_px, self.width_px)
        per_frame = self.frame(frames).reshape(batch, self.stack_k, -1)
        _, (h_n, _) = self.lstm(per_frame)
        return h_n[-1]


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, out_dim))


class _ScaledInputs(nn.Module):
    """Concatenates [feature, velocity / velocity_scale, target * target_scale] (scales kept as buffers)."""

    def __init__(self, velocity_scale_mps: float, target_scale: float) -> None:
        super().__init__()
        self.register_buffer("inv_velocity_scale", torch.tensor(1.0 / velocity_scale_mps))
        self.register_buffer("target_scale", torch.tensor(float(target_scale)))

    def forward(self, feature: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return torch.cat([feature, velocity * self.inv_velocity_scale, target * self.target_scale], dim=1)


class ActorHead(nn.Module):
    """[feature, velocity, target] -> tanh action (vx, vy) in [-1, 1]."""

    def __init__(self, feature_dim: int, velocity_dim: int, target_dim: int, hidden: int, action_dim: int,
                 velocity_scale_mps: float, target_scale: float) -> None:
        super().__init__()
        self.inputs = _ScaledInputs(velocity_scale_mps, target_scale)
        self.mlp = _mlp(feature_dim + velocity_dim + target_dim, hidden, action_dim)
        # Small last layer (DDPG paper, 3e-3): the untrained actor starts near action 0, not saturated.
        nn.init.uniform_(self.mlp[-1].weight, -3e-3, 3e-3)
        nn.init.uniform_(self.mlp[-1].bias, -3e-3, 3e-3)

    def forward(self, feature: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(self.inputs(feature, velocity, target)))


class CriticHead(nn.Module):
    """[feature, velocity, target, action] -> Q (B,)."""

    def __init__(self, feature_dim: int, velocity_dim: int, target_dim: int, hidden: int, action_dim: int,
                 velocity_scale_mps: float, target_scale: float) -> None:
        super().__init__()
        self.inputs = _ScaledInputs(velocity_scale_mps, target_scale)
        self.mlp = _mlp(feature_dim + velocity_dim + target_dim + action_dim, hidden, 1)

    def forward(self, feature: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.inputs(feature, velocity, target), action], dim=1)
        return self.mlp(x).squeeze(-1)


class Actor(nn.Module):
    """The deployable policy: (depth, velocity, target) -> action; the module that is exported to ONNX."""

    def __init__(self, encoder: DepthLSTMEncoder, head: ActorHead) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, depth: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(depth), velocity, target)


class Critic(nn.Module):
    """Q(s, a): its own LSTM encoder (which the actor may share, see `policy.ddpg`) and a head.

    `twin_head`, when given, is a second Q head on the same feature (TD3's clipped double Q: the TD
    target takes the smaller of the two target Qs); `forward` and the actor's loss use `head` alone.
    """

    def __init__(self, encoder: DepthLSTMEncoder, head: CriticHead, twin_head: CriticHead | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head
        self.twin_head = twin_head

    def forward(self, depth: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(depth), velocity, target, action)
