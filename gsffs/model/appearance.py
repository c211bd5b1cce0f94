"""The appearance embedding: one affine colour transform per training image, rgb' = A rgb + b
(training only; it absorbs illumination and exposure changes between the images)."""

from __future__ import annotations

import torch


class AppearanceEmbedding(torch.nn.Module):
    """Per-training-image affine colour transform, identity at the start."""

    def __init__(self, n_images: int) -> None:
        super().__init__()
        self.matrix = torch.nn.Parameter(torch.eye(3).repeat(n_images, 1, 1))
        self.bias = torch.nn.Parameter(torch.zeros(n_images, 3))

    def forward(self, rgb: torch.Tensor, image_slot: int) -> torch.Tensor:
        return rgb @ self.matrix[image_slot].T + self.bias[image_slot]

    def tensors(self) -> dict[str, torch.Tensor]:
        """The checkpoint entries (``appearance.matrix`` / ``appearance.bias``)."""
        return {
            "appearance.matrix": self.matrix.detach().contiguous(),
            "appearance.bias": self.bias.detach().contiguous(),
        }

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> AppearanceEmbedding | None:
        """The embedding a checkpoint holds, or None when it holds none."""
        if "appearance.matrix" not in tensors:
            return None
        emb = cls(tensors["appearance.matrix"].shape[0])
        with torch.no_grad():
            emb.matrix.copy_(tensors["appearance.matrix"])
            emb.bias.copy_(tensors["appearance.bias"])
        return emb
