"""taichi-remix: online RGB-D dense reconstruction (RemixFusion) in Taichi and PyTorch."""

__version__ = "0.1.0"
