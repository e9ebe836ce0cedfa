"""A tiny point-map network that follows the ``torch`` predictor's model contract (tests load it by "module:Class").

From images [S, 3, H, W] in [0, 1]: a conv net gives per-pixel depth (1 + softplus) and a confidence logit; fixed
pinhole intrinsics lift each frame's pixels to its camera; cameras sit on a line along x (``baseline`` buffer), and
the points of source i drift by ``motion`` * (t - i) at target time t, so P_i(t) depends on both indices.
"""

from __future__ import annotations

import torch
from torch import nn


class TinyPointmapModel(nn.Module):
    def __init__(self, hidden: int = 4, hfov_deg: float = 60.0, motion: float = 0.05):
        super().__init__()
        self.conv1 = nn.Conv2d(3, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 2, 1)
        self.register_buffer("baseline", torch.tensor([0.1, 0.0, 0.02]))
        self.hfov_deg = hfov_deg
        self.motion = motion

    def intrinsics(self, H: int, W: int) -> torch.Tensor:
        fx = 0.5 * W / torch.tan(torch.deg2rad(torch.tensor(self.hfov_deg / 2)))
        return torch.tensor([[fx, 0.0, (W - 1) / 2], [0.0, fx, (H - 1) / 2], [0.0, 0.0, 1.0]])

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        S, _, H, W = images.shape
        h = self.conv2(torch.relu(self.conv1(images * 2 - 1)))
        depth = 1.0 + nn.functional.softplus(h[:, 0])                                # [S, H, W]
        conf_i = 1.0 + torch.exp(h[:, 1].clamp(-10, 10))                              # [S, H, W]
        K = self.intrinsics(H, W).to(images)
        v, u = torch.meshgrid(torch.arange(H, dtype=images.dtype, device=images.device),
                              torch.arange(W, dtype=images.dtype, device=images.device), indexing="ij")
        rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
        X_cam = depth[..., None] * rays                                               # [S, H, W, 3]
        T = torch.eye(4, dtype=images.dtype, device=images.device).repeat(S, 1, 1)
        T[:, :3, 3] = torch.arange(S, dtype=images.dtype, device=images.device)[:, None] * self.baseline
        X = X_cam + T[:, None, None, :3, 3]                                           # identity rotations
        dt = (torch.arange(S, device=images.device)[:, None] - torch.arange(S, device=images.device)[None, :])
        drift = self.motion * dt.to(images.dtype)                                     # [S_t, S_i]
        pts3d = X[None] + drift[..., None, None, None] * torch.tensor([1.0, 0.0, 0.0]).to(images)
        conf = conf_i[None] * (1.0 + 0.1 * dt.abs().to(images.dtype))[..., None, None]
        return {"pts3d": pts3d, "conf": conf, "T_chunk_cam": T, "K": K.expand(S, 3, 3)}
