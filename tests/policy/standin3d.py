"""A stand-in 3D encoder with VGGT's contract (images in, geometry tokens out), for the tests."""

import torch


class PatchDepth(torch.nn.Module):
    """(B, 3, H, W) uint8 of camera "main" → (B, 16, 24) tokens from 4×4 patches."""

    def __init__(self) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(3, 24)

    def forward(self, batch: dict) -> torch.Tensor:
        x = batch["observation.images.main"].float() / 255
        x = torch.nn.functional.adaptive_avg_pool2d(x, 4).flatten(2).transpose(1, 2)
        return self.proj(x)


def build() -> tuple[torch.nn.Module, int]:
    return PatchDepth(), 24
