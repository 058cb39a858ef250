"""Evaluate a run folder against its sequence's ground truth: ``metrics.json`` and the pictures.

``taichi-remix fuse`` calls :func:`evaluate_run` at the end of a run and ``taichi-remix eval`` calls it on
a finished run folder; both compute the same figures from the same files (traj.txt, traj_frontend.txt,
mesh.ply, mesh_coarse.ply and the sequence's frames). The ``run`` entry (timing, memory) is measured
by ``fuse`` and kept by ``eval``.
"""

from __future__ import annotations

import datetime
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .. import __version__
from ..errors import UserError, notice
from ..io.atomic import write_text_atomic
from ..io.frame import Sequence
from ..io.mesh import read_ply, write_ply
from ..io.trajectory import read_tum
from .ate import associate, ate, match
from .culling import TOLERANCE
from .mesh_metrics import compare_surfaces, culled_samples
from .pictures import error_colors, trajectory_png, view_png
from .rendering import FrameScores, frame_scores, summarise
from .rpe import rpe

TRAJECTORIES = ("traj.txt", "traj_frontend.txt")
MESHES = ("mesh.ply", "mesh_coarse.ply")
ERROR_MESH = "mesh_error.ply"
ERROR_MESH_MAX = 0.05  # metres at the top of the error colour map
VIEWS = 3  # rendered views written as pictures


@dataclass(frozen=True)
class EvalOptions:
    """How a run is evaluated (``taichi-remix eval`` flags)."""

    align_scale: bool = False
    """Align trajectories with scale (Umeyama) instead of rigidly (Horn)."""
    icp: bool = False
    """ICP-align each culled reconstruction onto the ground truth before the mesh metrics."""
    spacing: float = 0.01
    """Metres between surface samples of a mesh."""
    cull_every: int = 5
    """Frames between the views that cull the meshes."""
    render_every: int = 10
    """Frames between the frames the rendering metrics use."""
    tolerance: float = TOLERANCE
    """Metres a surface point may lie behind a view's depth and still count as seen."""


def _finite(value: Any) -> Any:
    """JSON-safe copy: nan and inf become null, numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _estimate_per_frame(sequence: Sequence, path: Path) -> dict[int, np.ndarray]:
    """Frame index -> estimated pose, matched by timestamp."""
    stamps, poses = read_tum(path)
    i_seq, i_est = associate(sequence.timestamps, stamps, max_diff=1e-4)
    return {int(i): poses[j] for i, j in zip(i_seq, i_est)}


def _trajectory_metrics(run: Path, sequence: Sequence, options: EvalOptions) -> dict[str, Any]:
    gt = [(r.timestamp, r.gt_pose) for r in sequence.records if r.gt_pose is not None]
    gt_t, gt_T = np.array([t for t, _ in gt]), np.array([T for _, T in gt])
    out: dict[str, Any] = {"align": "sim3" if options.align_scale else "se3"}
    for name in TRAJECTORIES:
        if not (run / name).is_file():
            continue
        est_t, est_T = read_tum(run / name)
        try:
            a = ate(est_t, est_T, gt_t, gt_T, with_scale=options.align_scale)
            r = rpe(est_t, est_T, gt_t, gt_T, alignment=a.alignment)
        except ValueError as e:
            notice(f"{run / name}: no trajectory metrics ({e})")
            continue
        out[name] = {"ate": {"rmse_m": a.rmse, "mean_m": a.mean, "median_m": a.median, "std_m": a.std,
                             "min_m": a.min, "max_m": a.max, "matched": a.matched},
                     "rpe": {"translation_rmse_m": r.translation_rmse, "translation_mean_m": r.translation_mean,
                             "rotation_rmse_deg": r.rotation_rmse, "rotation_mean_deg": r.rotation_mean,
                             "pairs": r.pairs}}
        if name == TRAJECTORIES[0]:
            i_est, i_gt = match(est_t, gt_t)
            positions = est_T[i_est, :3, 3] @ a.alignment[:3, :3].T + a.alignment[:3, 3]
            trajectory_png(run / "trajectory.png", a.stamps, positions, gt_T[i_gt, :3, 3], a.errors,
                           f"{run.name}: ATE RMSE {100 * a.rmse:.2f} cm over {a.matched} poses")
    return out


def _views(sequence: Sequence, poses: dict[int, np.ndarray], every: int):
    indices = [i for i in range(0, len(sequence), every) if i in poses]
    return lambda: ((sequence[i].depth, poses[i]) for i in indices)


def _mesh_metrics(run: Path, sequence: Sequence, estimate: dict[int, np.ndarray], gt_mesh: Path,
                  options: EvalOptions) -> dict[str, Any]:
    truth = read_ply(gt_mesh)
    gt_poses = {i: r.gt_pose for i, r in enumerate(sequence.records) if r.gt_pose is not None}
    out: dict[str, Any] = {"ground_truth": str(Path(gt_mesh).resolve()), "culling": {"every": options.cull_every,
                           "tolerance_m": options.tolerance}, "icp": options.icp, "spacing_m": options.spacing}
    truth_samples = culled_samples(truth, _views(sequence, gt_poses, options.cull_every), sequence.intrinsics,
                                   options.spacing, options.tolerance)
    for name in MESHES:
        if not (run / name).is_file():
            continue
        mesh = read_ply(run / name)
        try:
            result = compare_surfaces(mesh, truth_samples, _views(sequence, estimate, options.cull_every),
                                      sequence.intrinsics, options.spacing, options.icp, tolerance=options.tolerance)
        except ValueError as e:
            notice(f"{run / name}: no mesh metrics ({e})")
            continue
        m = result.metrics
        out[name] = {"accuracy_m": m.accuracy, "completion_m": m.completion,
                     "completion_ratio_5cm": m.completion_ratio_5cm, "completion_ratio_10cm": m.completion_ratio_10cm,
                     "precision": m.precision, "recall": m.recall, "f1": m.f1, "f1_threshold_m": m.threshold,
                     "samples": list(result.samples), "icp_alignment": result.alignment.tolist()}
        if name == MESHES[0] and isinstance(mesh, trimesh.Trimesh):
            write_ply(run / ERROR_MESH, mesh.vertices, mesh.faces, error_colors(result.vertex_error, ERROR_MESH_MAX))
            out["error_mesh"] = {"file": ERROR_MESH, "colormap": "turbo", "max_m": ERROR_MESH_MAX,
                                 "grey": "culled (seen by no view)"}
    return out


def _rendering_metrics(run: Path, sequence: Sequence, estimate: dict[int, np.ndarray],
                       options: EvalOptions) -> dict[str, Any]:
    from .raster import MeshRenderer

    indices = [i for i in range(0, len(sequence), options.render_every) if i in estimate]
    pictured = set(indices[:: max(1, math.ceil(len(indices) / VIEWS))][:VIEWS]) if indices else set()
    out: dict[str, Any] = {"every": options.render_every,
                           "lpips": "not computed: its network weights cannot be fetched offline"}
    for name in MESHES:
        if not (run / name).is_file():
            continue
        mesh = read_ply(run / name)
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            continue
        renderer = MeshRenderer.from_mesh(mesh)
        scores: dict[int, FrameScores] = {}
        for i in indices:
            frame = sequence[i]
            depth, rgb = renderer.render(sequence.intrinsics, estimate[i])
            scores[i] = frame_scores(frame.rgb, frame.depth, rgb, depth)
            if name == MESHES[0] and i in pictured:
                s = scores[i]
                view_png(run / "views" / f"frame_{i:06d}.png", frame.rgb, frame.depth, rgb, depth,
                         f"{run.name} frame {i}, {name}: PSNR {s.psnr:.2f} dB, SSIM {s.ssim:.3f}, "
                         f"depth L1 {100 * s.depth_l1:.2f} cm, coverage {100 * s.coverage:.0f} %")
        out[name] = summarise(scores)
    return out


def evaluate_run(run: Path, sequence: Sequence, gt_mesh: Path | None = None,
                 options: EvalOptions = EvalOptions(), run_info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate the run folder ``run`` against ``sequence``; write ``metrics.json`` and the pictures.

    Trajectory metrics need ground-truth poses, mesh metrics ``gt_mesh`` (a mesh or point cloud),
    rendering metrics only the frames and ``traj.txt``; what cannot be computed is left out with a
    notice. ``run_info`` (timing, memory, config hash) replaces the ``run`` entry of an existing
    ``metrics.json``, which is kept otherwise.

    Returns:
        The metrics written.
    """
    path = run / "metrics.json"
    previous: dict[str, Any] = {}
    if path.is_file():
        try:
            previous = json.loads(path.read_text())
        except (OSError, ValueError):
            notice(f"{path}: unreadable, rewritten")
    metrics: dict[str, Any] = {
        "taichi_remix": __version__,
        "evaluated": datetime.datetime.now().isoformat(timespec="seconds"),
        "sequence": {"path": str(sequence.path), "layout": sequence.layout, "frames": len(sequence)},
        "options": asdict(options),
    }
    if not (run / TRAJECTORIES[0]).is_file():
        raise UserError("no traj.txt: not a finished run folder", path=run)
    (run / "views").mkdir(exist_ok=True)
    if not sequence.has_ground_truth:
        notice(f"{sequence.path}: no ground-truth poses, so the evaluation has no trajectory or mesh metrics")
    else:
        metrics["trajectory"] = _trajectory_metrics(run, sequence, options)
    estimate = _estimate_per_frame(sequence, run / TRAJECTORIES[0])
    if gt_mesh is not None and sequence.has_ground_truth:
        metrics["mesh"] = _mesh_metrics(run, sequence, estimate, gt_mesh, options)
    elif sequence.has_ground_truth:
        notice(f"{sequence.path}: no ground-truth mesh (--gt-mesh, or gt_mesh.ply in the sequence), so no mesh "
               "metrics")
    metrics["rendering"] = _rendering_metrics(run, sequence, estimate, options)
    metrics["run"] = run_info if run_info is not None else previous.get("run")
    write_text_atomic(path, json.dumps(_finite(metrics), indent=2) + "\n")
    return metrics


def _number(value: Any, scale: float = 1.0, spec: str = ".2f") -> str:
    return "n/a" if value is None or not math.isfinite(value) else format(scale * value, spec)


def summary(metrics: dict[str, Any]) -> str:
    """A short table of the headline figures (cm, dB, frames/s)."""
    rows: list[tuple[str, str]] = []
    for name, t in metrics.get("trajectory", {}).items():
        if name in TRAJECTORIES:
            a, r = t["ate"], t["rpe"]
            line = (f"{_number(a['rmse_m'], 100)} cm ({a['matched']} poses); RPE "
                    f"{_number(r['translation_rmse_m'], 100)} cm, {_number(r['rotation_rmse_deg'])} deg")
            rows.append((f"ATE RMSE {name}", line))
    for name, m in metrics.get("mesh", {}).items():
        if name in MESHES:
            line = (f"acc {_number(m['accuracy_m'], 100)} cm, comp {_number(m['completion_m'], 100)} cm, "
                    f"ratio@5cm {_number(m['completion_ratio_5cm'], 100, '.1f')} %, F1 {_number(m['f1'], spec='.3f')}")
            rows.append((f"mesh {name}", line))
    for name, r in metrics.get("rendering", {}).items():
        if name in MESHES:
            line = (f"PSNR {_number(r['psnr_db'])} dB, SSIM {_number(r['ssim'], spec='.3f')}, depth L1 "
                    f"{_number(r['depth_l1_m'], 100)} cm, coverage {_number(r['coverage'], 100, '.0f')} %")
            rows.append((f"render {name}", line))
    info = metrics.get("run") or {}
    if info:
        line = (f"{_number(info.get('total_fps'))} frames/s total, tracking {_number(info.get('tracking_fps'))}, "
                f"mapping {_number(info.get('mapping_fps'))}; peak RSS {_number(info.get('peak_rss_mib'), spec='.0f')} MiB")
        if info.get("peak_gpu_mib") is not None:
            line += f", GPU {_number(info['peak_gpu_mib'], spec='.0f')} MiB"
        rows.append(("speed", line))
    width = max((len(k) for k, _ in rows), default=0)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
