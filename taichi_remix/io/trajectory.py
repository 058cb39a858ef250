"""Trajectory files: TUM (read/write, evo-compatible), Open3D .log, and one-4x4-per-line files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import is_rigid, pose_to_tum, tum_to_pose
from .atomic import write_text_atomic
from .textfile import read_number_rows


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` per line).

    Returns:
        timestamps [N] float64 and camera-to-world poses [N, 4, 4] float64, in file order.

    Raises:
        UserError: missing file, a malformed line, non-finite numbers or a zero quaternion.
    """
    path = Path(path)
    rows = read_number_rows(path, 8)
    if not rows:
        raise UserError("trajectory file holds no poses", path=path)
    data = np.array([r for _, r in rows], dtype=np.float64)
    for (lineno, _), row in zip(rows, data):
        if not np.all(np.isfinite(row)):
            raise UserError(f"line {lineno}: non-finite number", path=path)
        if np.linalg.norm(row[4:8]) < 1e-9:
            raise UserError(f"line {lineno}: zero-length quaternion", path=path)
    return data[:, 0], tum_to_pose(data[:, 1:8])


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write camera-to-world poses [N, 4, 4] as a TUM trajectory, sorted by timestamp, atomically."""
    timestamps = np.asarray(timestamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(timestamps), 4, 4):
        raise ValueError(f"{len(timestamps)} timestamps but poses of shape {poses.shape}")
    order = np.argsort(timestamps, kind="stable")
    tum = pose_to_tum(poses[order])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in row) for t, row in zip(timestamps[order], tum)]
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_matrix_per_line(path: str | Path) -> list[np.ndarray | None]:
    """Read a file with one row-major 4x4 pose (16 numbers) per line (Replica/NICE-SLAM ``traj.txt``).

    A pose with non-finite numbers is returned as None (the frame has no ground truth).
    """
    path = Path(path)
    return [_checked_pose(np.array(v).reshape(4, 4), path, lineno) for lineno, v in read_number_rows(path, 16)]


def read_matrix_file(path: str | Path, shape: tuple[int, int] = (4, 4)) -> np.ndarray:
    """Read one whitespace-separated matrix of ``shape`` (e.g. a 7-Scenes ``pose.txt`` or a 3x3 K)."""
    path = Path(path)
    values = [x for _, row in read_number_rows(path, None) for x in row]
    if len(values) != shape[0] * shape[1]:
        raise UserError(f"expected a {shape[0]}x{shape[1]} matrix, found {len(values)} numbers", path=path)
    return np.array(values, dtype=np.float64).reshape(shape)


def read_pose_file(path: str | Path) -> np.ndarray | None:
    """Read one 4x4 camera-to-world pose file; None when it holds inf/NaN (ScanNet's invalid poses)."""
    path = Path(path)
    return _checked_pose(read_matrix_file(path), path, None)


def read_open3d_log(path: str | Path) -> list[np.ndarray]:
    """Read an Open3D/Redwood ``.log`` trajectory: per pose a metadata line ``i j k`` and 4 matrix rows."""
    path = Path(path)
    rows = read_number_rows(path, None)
    if len(rows) % 5:
        raise UserError(f"an Open3D .log has 5 lines per pose, found {len(rows)} lines", path=path)
    poses = []
    for k in range(0, len(rows), 5):
        block = rows[k + 1:k + 5]
        if len(rows[k][1]) != 3 or any(len(r) != 4 for _, r in block):
            raise UserError(f"line {rows[k][0]}: malformed pose block (expect 'i j k' then 4x4)", path=path)
        pose = _checked_pose(np.array([r for _, r in block]), path, rows[k][0])
        if pose is None:
            raise UserError(f"line {rows[k][0]}: non-finite pose", path=path)
        poses.append(pose)
    return poses


def _checked_pose(T: np.ndarray, path: Path, lineno: int | None) -> np.ndarray | None:
    if not np.all(np.isfinite(T)):
        return None
    if not is_rigid(T, tol=1e-3):
        where = f"line {lineno}: " if lineno else ""
        raise UserError(f"{where}not a rigid transform (rotation not orthonormal or bad last row)",
                        path=path)
    return T
