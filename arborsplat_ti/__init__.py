"""ArborSplat-TI: online semantic 3D Gaussian Splatting SLAM for orchards, with Taichi kernels."""

__version__ = "0.1.0"
