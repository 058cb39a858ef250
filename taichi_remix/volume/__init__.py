"""Sparse TSDF volumes in Taichi fields: layout, integration, queries, ray casting, meshes."""
