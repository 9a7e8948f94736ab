"""Differentiable Gaussian-splat rasterizer in Warp."""
