"""The learned half of RemixFusion in pure PyTorch (encodings, decoders, renderer, losses, pose MLP).

Installed as ``taichi_remix.nn``; it imports neither Taichi nor the CLI.
"""
