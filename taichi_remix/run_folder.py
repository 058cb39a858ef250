"""The run folder a user gets: config.yaml, meshes, trajectories, metrics, pictures, checkpoint (each file
written atomically), and ``run.json``, the record of what the run read, from which ``taichi-remix eval``
reopens the sequence."""

from __future__ import annotations

import datetime
import hashlib
import json
import resource
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import UserError
from .io.atomic import write_text_atomic

if TYPE_CHECKING:
    from .backend import Backend
    from .config import Config
    from .slam import Reconstruction

RECORD = "run.json"
GT_MESH = "gt_mesh.ply"  # a sequence's ground-truth surface, when it ships one (synthetic, Replica-like)


def make_run_dir(out: Path | None, runs_root: Path = Path("runs")) -> Path:
    """Create the run folder: ``out``, or a new timestamped folder under ``runs_root``.

    Raises:
        UserError: ``out`` is a file or cannot be created.
    """
    if out is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = runs_root / stamp
        n = 1
        while out.exists():
            n += 1
            out = runs_root / f"{stamp}-{n}"
    if out.exists() and not out.is_dir():
        raise UserError("output path exists and is not a folder", path=out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder ({e.strerror})", path=out) from None
    return out


def write_record(run: Path, sequence_path: Path, sequence_options: dict[str, Any], **settings: Any) -> None:
    """Write ``run.json``: the sequence (absolute path and reader options) and the run's settings."""
    record = {"started": datetime.datetime.now().isoformat(timespec="seconds"),
              "sequence": {"path": str(Path(sequence_path).resolve()), "options": sequence_options},
              **settings}
    write_text_atomic(run / RECORD, json.dumps(record, indent=2, default=list) + "\n")


def read_record(run: Path) -> dict[str, Any]:
    """The ``run.json`` of a run folder.

    Raises:
        UserError: the folder or its record is missing or unreadable.
    """
    if not run.is_dir():
        raise UserError("run folder not found", path=run)
    path = run / RECORD
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"no {RECORD}: not a run folder written by taichi-remix fuse", path=run) from None
    except (OSError, ValueError) as e:
        raise UserError(f"unreadable run record ({e})", path=path) from None
    sequence = record.get("sequence") if isinstance(record, dict) else None
    if not isinstance(sequence, dict) or not isinstance(sequence.get("options"), dict) or "path" not in sequence:
        raise UserError("run record lacks the sequence's path and options", path=path)
    return record


def ground_truth_mesh(sequence_path: Path, given: Path | None) -> Path | None:
    """The ground-truth surface to evaluate meshes against: ``given``, else the sequence's gt_mesh.ply."""
    if given is not None:
        return given
    candidate = Path(sequence_path) / GT_MESH
    return candidate if candidate.is_file() else None


def frame_ranges(indices: list[int]) -> list[list[int]]:
    """Sorted frame indices as inclusive ranges: [3, 4, 5, 9] -> [[3, 5], [9, 9]]."""
    out: list[list[int]] = []
    for i in sorted(indices):
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


def config_hash(cfg: Config) -> str:
    """A short SHA-256 of the resolved config's values (equal configs, equal hashes)."""
    from .config_files import config_to_dict

    text = json.dumps(config_to_dict(cfg), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_info(cfg: Config, recon: Reconstruction, wall_s: float, backend: Backend) -> dict[str, Any]:
    """metrics.json's ``run`` entry: frame rates, peak memory, the config hash, untracked frames.

    Args:
        recon: the finished :class:`~taichi_remix.slam.Reconstruction`.
        wall_s: seconds of the whole frame loop (final mapping pass included).
    """
    n = len(recon.timestamps)
    flagged = recon.frontend.flagged()
    busy = recon.backend.busy_s if recon.backend is not None else 0.0
    return {"frames": n, "wall_s": wall_s, "total_fps": n / wall_s if wall_s > 0 else None,
            "tracking_fps": n / recon.frontend_s if recon.frontend_s > 0 else None,
            "mapping_fps": n / busy if busy > 0 else None, "tracking_s": recon.frontend_s, "mapping_s": busy,
            "threaded": recon.threaded, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "arch": backend.arch, "threads": backend.threads, "config_hash": config_hash(cfg),
            "flagged_frames": {"count": len(flagged), "ranges": frame_ranges(flagged)}}
