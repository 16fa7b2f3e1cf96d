"""Taichi kernels of ArborSplat-TI and their thin torch wrappers.

- `rasterize`: differentiable splat rasterizer (RGB + semantic logits + opacity + depth).
"""
