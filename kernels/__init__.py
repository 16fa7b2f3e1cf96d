"""Taichi kernels of ArborSplat-TI and their thin torch wrappers.

- `rasterize`: differentiable splat rasterizer (RGB + semantic logits + opacity + depth), returning
  a `RasterOutput`.
"""
from .rasterize import RasterOutput, rasterize

__all__ = ["RasterOutput", "rasterize"]
