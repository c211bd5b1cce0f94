"""Differentiable Gaussian rasterization on tensors (knows no model)."""
