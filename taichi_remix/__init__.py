"""taichi-remix: online RGB-D dense reconstruction (RemixFusion) in Taichi and PyTorch.

The Python API (names load on first use, so ``import taichi_remix`` stays light)::

    import taichi_remix as tr

    seq = tr.open_sequence("path/to/sequence")              # TUM, Replica, 3DMatch, ScanNet, generic
    rec = tr.Reconstruction(tr.load_config("lite"))         # poses="gt" or an [N, 4, 4] array to fuse at
    result = rec.run(seq)                                   # a RunResult
    result.poses, result.flagged, result.wall_s             # trajectory, tracking health, timing
    result.mesh.save("mesh.ply")                            # the mixed mesh, with colours and normals
    tr.write_tum("traj.txt", result.timestamps, result.poses)
"""

import os
from importlib import import_module
from typing import Any

__version__ = "0.1.0"

# Taichi prints a banner to stdout when it is imported, which a user's script or a pipe reading our stdout
# does not want; init_backend logs the version at debug level instead.
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

_API = {
    "open_sequence": "io.sequence",
    "load_config": "config_files",
    "Config": "config",
    "init_backend": "backend",
    "Reconstruction": "slam",
    "RunResult": "result",
    "PoseSource": "pose_source",
    "Mesh": "volume.mesh",
    "write_tum": "io.trajectory",
    "ate": "eval.ate",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name not in _API:
        raise AttributeError(f"module 'taichi_remix' has no attribute {name!r}")
    value = getattr(import_module(f".{_API[name]}", __name__), name)
    globals()[name] = value
    return value
