"""Writing frames into the on-disk layouts the readers read: TUM RGB-D, 7-Scenes and Replica (NICE-SLAM).

What each layout keeps of a frame:

- ``tum``: ``rgb/<t>.png``, ``depth/<t + offset>.png`` (1/5000 m), ``rgb.txt``, ``depth.txt``,
  ``groundtruth.txt`` (the poses at the colour timestamps), ``calibration.txt``. Timestamps are the
  frames'; ``depth_offset`` shifts the depth clock as in the real recordings, where the two streams are
  a few milliseconds apart and paired by nearest timestamp.
- ``7scenes``: ``frame-XXXXXX.color.png``, ``.depth.png`` (mm, 65535 = no depth), ``.pose.txt``,
  ``camera-intrinsics.txt``; frames numbered from 0 in order (the layout has no clock).
- ``replica``: ``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png`` (1/6553.5 m), ``traj.txt`` (one
  row-major 4x4 per frame, NaN for a frame without ground truth) and ``cam_params.json``, all in ``out``
  (a scene folder); frames numbered from 0 in order.

Depth beyond what 16 bits hold at the layout's scale (13.1 m TUM, 10 m Replica, 65.5 m 7-Scenes) is
written as missing.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import Intrinsics
from .atomic import write_text_atomic
from .frame import Frame
from .images import write_color, write_depth_png
from .layouts import replica, threedmatch, tum
from .trajectory import write_tum

LAYOUTS = ("tum", "7scenes", "replica")
_MAX_RAW = 65535


def export_sequence(frames: Iterable[Frame], out: Path, layout: str, intrinsics: Intrinsics,
                    depth_offset: float = 0.0) -> Path:
    """Write ``frames`` into the new (or empty) folder ``out`` in ``layout``.

    Args:
        frames: frames of ``intrinsics``' size, in playback order (any iterable: a generator is read once).
        out: the sequence folder to create.
        layout: ``tum``, ``7scenes`` or ``replica`` (see the module docstring for the files).
        intrinsics: the camera of every frame.
        depth_offset: seconds added to the depth timestamps (``tum`` only); keep it well under the
            readers' pairing tolerance (0.02 s) and the frame spacing.

    Returns:
        ``out``.

    Raises:
        UserError: an unknown layout, ``out`` existing and not empty, or no frames.
        ValueError: a frame whose size differs from ``intrinsics``, or an offset given for another layout.
    """
    out = Path(out)
    if layout not in LAYOUTS:
        raise UserError(f"unknown layout '{layout}' to write (choose {', '.join(LAYOUTS)})")
    if depth_offset and layout != "tum":
        raise ValueError(f"a depth clock offset exists only in the tum layout, not {layout}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("output folder exists and is not empty", path=out)
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise UserError("no frames to write", path=out)
    checked = _checked(itertools.chain([first], it), intrinsics)
    out.mkdir(parents=True, exist_ok=True)
    if layout == "tum":
        _write_tum(checked, out, intrinsics, depth_offset)
    elif layout == "7scenes":
        _write_7scenes(checked, out, intrinsics)
    else:
        _write_replica(checked, out, intrinsics)
    return out


def _checked(frames: Iterable[Frame], intrinsics: Intrinsics) -> Iterable[Frame]:
    shape = (intrinsics.height, intrinsics.width)
    for frame in frames:
        if frame.depth.shape != shape or frame.rgb.shape != (*shape, 3):
            raise ValueError(f"frame {frame.index} is {frame.depth.shape[1]}x{frame.depth.shape[0]} (colour "
                             f"{frame.rgb.shape}), the intrinsics are {intrinsics.width}x{intrinsics.height}")
        yield frame


def _in_range(depth: np.ndarray, scale: float) -> np.ndarray:
    """``depth`` with what the 16-bit format cannot hold at ``scale`` set missing."""
    return np.where(np.round(depth * scale) <= _MAX_RAW, depth, 0.0)


def _write_tum(frames: Iterable[Frame], out: Path, intr: Intrinsics, depth_offset: float) -> None:
    (out / "rgb").mkdir()
    (out / "depth").mkdir()
    rgb_lines, depth_lines, stamps, poses = [], [], [], []
    for frame in frames:
        t_rgb, t_depth = f"{frame.timestamp:.6f}", f"{frame.timestamp + depth_offset:.6f}"
        write_color(out / "rgb" / f"{t_rgb}.png", frame.rgb)
        write_depth_png(out / "depth" / f"{t_depth}.png", _in_range(frame.depth, tum.DEPTH_SCALE), tum.DEPTH_SCALE)
        rgb_lines.append(f"{t_rgb} rgb/{t_rgb}.png")
        depth_lines.append(f"{t_depth} depth/{t_depth}.png")
        if frame.gt_pose is not None:
            stamps.append(float(t_rgb))
            poses.append(frame.gt_pose)
    header = "# {0} images\n# file: 'taichi-remix export'\n# timestamp filename\n"
    write_text_atomic(out / "rgb.txt", header.format("color") + "".join(f"{s}\n" for s in rgb_lines))
    write_text_atomic(out / "depth.txt", header.format("depth") + "".join(f"{s}\n" for s in depth_lines))
    if poses:
        write_tum(out / "groundtruth.txt", np.array(stamps), np.array(poses))
    write_text_atomic(out / "calibration.txt", _numbers(np.array([intr.fx, intr.fy, intr.cx, intr.cy])) + "\n")


def _numbers(values: np.ndarray) -> str:
    """Space-separated shortest round-trip decimals of ``values``."""
    return " ".join(repr(float(v)) for v in values)


def _matrix_rows(T: np.ndarray) -> str:
    return "".join(_numbers(row) + "\n" for row in T)


def _write_7scenes(frames: Iterable[Frame], out: Path, intr: Intrinsics) -> None:
    scale = threedmatch.DEPTH_SCALE
    for n, frame in enumerate(frames):
        stem = out / f"frame-{n:06d}"
        write_color(stem.with_name(stem.name + ".color.png"), frame.rgb)
        depth = _in_range(frame.depth, scale)
        # 0 m would be read as 0 mm, which the readers also treat as missing; 7-Scenes writes 65535.
        missing = np.round(depth * scale) <= 0
        write_depth_png(stem.with_name(stem.name + ".depth.png"),
                        np.where(missing, threedmatch.INVALID_DEPTH / scale, depth), scale)
        if frame.gt_pose is not None:
            write_text_atomic(stem.with_name(stem.name + ".pose.txt"), _matrix_rows(frame.gt_pose))
    write_text_atomic(out / "camera-intrinsics.txt", _matrix_rows(intr.K))


def _write_replica(frames: Iterable[Frame], out: Path, intr: Intrinsics) -> None:
    scale = replica.DEPTH_SCALE
    (out / "results").mkdir()
    lines = []
    for n, frame in enumerate(frames):
        write_color(out / "results" / f"frame{n:06d}.jpg", frame.rgb)
        write_depth_png(out / "results" / f"depth{n:06d}.png", _in_range(frame.depth, scale), scale)
        pose = np.full((4, 4), np.nan) if frame.gt_pose is None else frame.gt_pose
        lines.append(_numbers(pose.ravel()))
    write_text_atomic(out / "traj.txt", "".join(f"{s}\n" for s in lines))
    camera = {"w": intr.width, "h": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
              "scale": scale}
    write_text_atomic(out / "cam_params.json", json.dumps({"camera": camera}, indent=4) + "\n")
