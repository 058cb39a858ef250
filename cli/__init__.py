"""The taichi-remix command line (click), installed as ``taichi_remix.cli``."""
