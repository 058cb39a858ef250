"""The run folder a user gets: config.yaml, meshes, trajectories, metrics, pictures, checkpoint (each file
written atomically), and ``run.json``, the record of what the run read, from which ``taichi-remix eval``
reopens the sequence."""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import resource
import shutil
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None
from typing import TYPE_CHECKING, Any

from .errors import UserError
from .io.atomic import write_text_atomic

if TYPE_CHECKING:
    from .backend import Backend
    from .config import Config
    from .io.frame import Sequence
    from .slam import Reconstruction

RECORD = "run.json"
LOCK = "run.lock"
CHECKPOINT = Path("checkpoint") / "state.pt"
"""The whole state of an interrupted run (:meth:`~taichi_remix.slam.Reconstruction.checkpoint`)."""
GT_MESH = "gt_mesh.ply"  # a sequence's ground-truth surface, when it ships one (synthetic, Replica-like)


class RunLock:
    """An exclusive lock on a run folder (``run.lock``, an advisory ``flock`` the kernel drops with the
    process), so that two processes never write one folder."""

    def __init__(self, folder: Path):
        self.path = folder / LOCK
        try:
            self._file = open(self.path, "a")  # noqa: SIM115 - held for the run's lifetime
        except OSError as e:
            raise UserError(f"cannot write in the run folder ({e.strerror})", path=folder) from None
        if fcntl is None:  # no flock (Windows): the folder checks alone
            return
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.close()
            raise UserError("another taichi-remix process is writing this run folder", path=folder) from None

    def release(self) -> None:
        """Remove the lock file and let go of the lock."""
        if not self._file.closed:
            self.path.unlink(missing_ok=True)
            self._file.close()


class RunFolder:
    """The folder of one run and what it holds: ``run.json`` (what the run read), ``config.yaml``, the
    trajectories and CSVs, the meshes, the mapping state and the checkpoint.

    Made by :meth:`create` (a new run) or :meth:`open` (an existing one); a folder opened for writing holds
    its lock (:class:`RunLock`) until :meth:`release`.
    """

    TRAJECTORY = "traj.txt"
    FRONTEND_TRAJECTORY = "traj_frontend.txt"
    MESH = "mesh.ply"
    COARSE_MESH = "mesh_coarse.ply"
    CONFIG = "config.yaml"

    def __init__(self, path: Path, lock: RunLock | None = None):
        self.path = Path(path)
        self.lock = lock
        self._record: dict[str, Any] | None = None

    @classmethod
    def create(cls, out: Path | None, runs_root: Path = Path("runs"), *, force: bool = False,
               inputs: Iterable[Path] = ()) -> RunFolder:
        """Create and lock the folder of a new run: ``out``, or a new timestamped folder under ``runs_root``.

        A folder belongs to one run: ``out`` must be new or empty; ``force`` empties a previous run's
        folder (one with run.json) first, and nothing else.

        Args:
            inputs: the sequence's folders; ``out`` may not be one of them (its files would overwrite the
                sequence's own, e.g. a Replica scene's traj.txt).

        Raises:
            UserError: ``out`` is a file, one of ``inputs``, not empty (without ``force``), not a run
                folder (with ``force``), written by another process, or cannot be created.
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
        if any(out.resolve() == Path(folder).resolve() for folder in inputs):
            raise UserError("the output folder is the sequence's own folder, whose files the run's would "
                            "overwrite; choose another --out", path=out)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"cannot create the output folder ({e.strerror})", path=out) from None
        lock = RunLock(out)
        present = [p for p in out.iterdir() if p.name != LOCK]
        if present and not force:
            lock.release()
            resume = f"continue it with fuse --resume {out}, or " if (out / CHECKPOINT).is_file() else ""
            raise UserError(f"the output folder is not empty; {resume}pass --force to replace the run in it, "
                            "or choose another --out", path=out)
        if present and not (out / RECORD).is_file():
            lock.release()
            raise UserError(f"the output folder holds files but no {RECORD}: --force replaces only a run "
                            "folder; choose another --out", path=out)
        for p in present:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        return cls(out, lock)

    @classmethod
    def open(cls, path: Path, write: bool = False) -> RunFolder:
        """An existing run folder (its ``run.json`` read and checked); ``write``: locked for this process.

        Raises:
            UserError: no run folder there, an unreadable or invalid record, or (``write``) another
                process writes it.
        """
        folder = cls(path)
        folder.record  # noqa: B018 - read and checked now, before any work
        if write:
            folder.lock = RunLock(folder.path)
        return folder

    def release(self) -> None:
        """Let go of the folder's lock (when this process holds it)."""
        if self.lock is not None:
            self.lock.release()

    # ----- the record of what the run read ------------------------------------------------------------
    @property
    def record(self) -> dict[str, Any]:
        """``run.json``, checked (:func:`read_record`)."""
        if self._record is None:
            self._record = read_record(self.path)
        return self._record

    def write_record(self, sequence_path: Path, sequence_options: dict[str, Any], fingerprint: str | None = None,
                     **settings: Any) -> str:
        """Write ``run.json``: a new run id, the sequence (absolute path, reader options and
        :meth:`~taichi_remix.io.frame.Sequence.fingerprint`) and the run's settings; returns the run id."""
        run_id = uuid.uuid4().hex
        self._record = {"run_id": run_id, "started": datetime.datetime.now().isoformat(timespec="seconds"),
                        "sequence": {"path": str(Path(sequence_path).resolve()), "options": sequence_options,
                                     "fingerprint": fingerprint},
                        **settings}
        self._write_record()
        return run_id

    def relocate_sequence(self, sequence_path: Path) -> None:
        """Point ``run.json`` at where the run's sequence lives now."""
        self.record["sequence"]["path"] = str(Path(sequence_path).resolve())
        self._write_record()

    def _write_record(self) -> None:
        write_text_atomic(self.path / RECORD, json.dumps(self._record, indent=2, default=list) + "\n")

    def sequence_options(self) -> dict[str, Any]:
        """The reader options the run recorded, as :func:`~taichi_remix.io.sequence.open_sequence` takes them."""
        options = dict(self.record["sequence"]["options"])
        if options.get("intrinsics") is not None:
            options["intrinsics"] = tuple(options["intrinsics"])
        return options

    @property
    def sequence_path(self) -> Path:
        """Where the run's sequence was (``run.json``)."""
        return Path(self.record["sequence"]["path"])

    # ----- config and checkpoint -------------------------------------------------------------------------
    def write_config(self, cfg: Config, header: str = "") -> None:
        """Write ``config.yaml``: the resolved config, every value with its meaning."""
        from .config_files import write_config

        write_config(cfg, self.path / self.CONFIG, header=header)

    def config(self) -> Config:
        """The run's config, read back from ``config.yaml``."""
        from .config_files import load_config

        return load_config(config=self.path / self.CONFIG)

    @property
    def checkpoint(self) -> Path:
        """Where the run's whole state is checkpointed (:data:`CHECKPOINT`)."""
        return self.path / CHECKPOINT

    # ----- the reconstruction -----------------------------------------------------------------------------
    def new_reconstruction(self, cfg: Config, poses: str = "tracked") -> Reconstruction:
        """A new reconstruction of the recorded run (Taichi initialised; ``run.json`` written), owned by it:
        its checkpoints carry the run id, so a resume knows them for this run's."""
        from .slam import Reconstruction

        recon = Reconstruction(cfg, poses)
        recon.owner = {"run_id": self.record.get("run_id")}
        return recon

    # ----- resuming ---------------------------------------------------------------------------------------
    def check_sequence(self, sequence: Sequence, sequence_path: Path) -> None:
        """Refuse (one line) frames other than those the run read (names, timestamps or count differ)."""
        recorded = self.record["sequence"].get("fingerprint")
        if recorded is not None and sequence.fingerprint() != recorded:
            raise UserError(f"these are not the frames the run in {self.path} read (their names, timestamps "
                            f"or count differ from its {RECORD}): resume it with its own sequence",
                            path=sequence_path)

    def resumed(self, sequence: Sequence, sequence_path: Path) -> Reconstruction:
        """The run's reconstruction at its last checkpoint (Taichi initialised), or started over when it was
        stopped before its first one; refused (one line) when the checkpoint is unreadable or another run's,
        is past the sequence's end, or ``config.yaml`` was edited since."""
        from .config_files import changed_keys
        from .errors import notice
        from .slam import Reconstruction

        cfg, record = self.config(), self.record
        if not self.checkpoint.is_file():
            notice(f"no checkpoint in {self.path} yet: starting its run over")
            return self.new_reconstruction(cfg, record.get("poses", "tracked"))
        try:
            recon = Reconstruction.restore(self.checkpoint)
        except UserError:
            raise
        except Exception as e:  # noqa: BLE001 - torch.load and unpickling raise many types for a damaged file
            raise UserError(f"unreadable checkpoint ({type(e).__name__}: {e})",
                            path=self.checkpoint) from None
        if recon.owner.get("run_id") != record.get("run_id"):
            raise UserError(f"this checkpoint belongs to another run than the {RECORD} beside it (run "
                            f"{recon.owner.get('run_id')}, not {record.get('run_id')}): it cannot be "
                            "resumed here", path=self.checkpoint)
        if recon.next_frame > len(sequence):
            raise UserError(f"the checkpoint is at frame {recon.next_frame} but the sequence has only "
                            f"{len(sequence)} frames", path=sequence_path)
        changed = changed_keys(recon.cfg, cfg)
        if changed:
            raise UserError(f"differs from the config the run started with ({', '.join(changed)}); a run "
                            "continues with its own config: undo the edit, or start a new run",
                            path=self.path / self.CONFIG)
        return recon

    # ----- outputs ----------------------------------------------------------------------------------------
    def save_progress(self, recon: Reconstruction) -> list[str]:
        """Write what the frames so far give: both trajectories, ``timings.csv``, ``profile.csv`` and, when
        tracking, ``tracking.csv``; returns the names written."""
        from .io.trajectory import write_tum
        from .profiling import PROFILE

        write_tum(self.path / self.TRAJECTORY, recon.timestamps, recon.poses)
        write_tum(self.path / self.FRONTEND_TRAJECTORY, recon.timestamps, recon.frontend_poses)
        texts = {"timings.csv": recon.frontend.fusion.timings_csv(), "profile.csv": PROFILE.csv()}
        if recon.pose_source.tracks:
            texts["tracking.csv"] = recon.frontend.tracking_csv()
        for name, text in texts.items():
            write_text_atomic(self.path / name, text)
        return [self.TRAJECTORY, self.FRONTEND_TRAJECTORY, *texts]

    def save_outputs(self, recon: Reconstruction) -> dict[str, Any]:
        """Write every output of a finished run: :meth:`save_progress`, ``mesh.ply``
        (:meth:`~taichi_remix.slam.Reconstruction.mesh`), ``mesh_coarse.ply`` and, with the mixed field,
        ``mapping.csv``; returns {name: what it holds} (meshes: their
        :class:`~taichi_remix.volume.mesh.Mesh`)."""
        written: dict[str, Any] = {name: None for name in self.save_progress(recon)}
        mesh = recon.mesh()
        mesh.save(self.path / self.MESH)
        coarse = recon.coarse_mesh()
        coarse.save(self.path / self.COARSE_MESH)
        written |= {self.MESH: mesh, self.COARSE_MESH: coarse}
        if recon.mesh_source == "mixed":
            write_text_atomic(self.path / "mapping.csv", recon.online_map.csv())
            written |= {"mapping.csv": None}
        return written


def read_record(run: Path) -> dict[str, Any]:
    """The ``run.json`` of a run folder.

    Raises:
        UserError: the folder or its record is missing or unreadable.
    """
    if not run.is_dir():
        raise UserError("run folder not found", path=run)
    path = run / RECORD
    try:
        record = json.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise UserError(f"no {RECORD}: not a run folder written by taichi-remix fuse", path=run) from None
    except (OSError, ValueError) as e:
        raise UserError(f"unreadable run record ({e})", path=path) from None
    sequence = record.get("sequence") if isinstance(record, dict) else None
    if not isinstance(sequence, dict) or not isinstance(sequence.get("options"), dict) \
            or not isinstance(sequence.get("path"), str):
        raise UserError("run record lacks the sequence's path and options", path=path)
    for key, value in (("run_id", record.get("run_id")), ("sequence fingerprint", sequence.get("fingerprint"))):
        if value is not None and not isinstance(value, str):
            raise UserError(f"run record's {key} must be text, got {value!r}", path=path)
    sequence["options"] = _checked_options(sequence["options"], path)
    return record


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _whole(lo: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo


SEQUENCE_OPTIONS: dict[str, tuple[Any, Callable[[Any], bool], str]] = {
    "dataset": (None, lambda v: v is None or isinstance(v, str), "a layout name or null"),
    "intrinsics": (None, lambda v: v is None or (isinstance(v, list) and len(v) == 4 and all(map(_number, v))),
                   "4 numbers or null"),
    "depth_scale": (None, lambda v: v is None or (_number(v) and v > 0), "a positive number or null"),
    "start": (0, _whole(0), "a whole number >= 0"),
    "stride": (1, _whole(1), "a whole number >= 1"),
    "max_frames": (None, lambda v: v is None or _whole(1)(v), "a whole number >= 1 or null"),
    "tolerance": (0.02, lambda v: _number(v) and v >= 0, "a number >= 0"),
    "sort_timestamps": (False, lambda v: isinstance(v, bool), "true or false"),
}
"""The reader options a run records: (default when absent, check, what the check wants)."""


def _checked_options(options: dict[str, Any], path: Path) -> dict[str, Any]:
    """The recorded reader options, checked, with defaults for the absent ones (one-line errors)."""
    unknown = sorted(set(options) - set(SEQUENCE_OPTIONS))
    if unknown:
        raise UserError(f"unknown sequence option(s) {', '.join(map(repr, unknown))} in the run record", path=path)
    out = {}
    for key, (default, ok, wanted) in SEQUENCE_OPTIONS.items():
        value = options.get(key, default)
        if not ok(value):
            raise UserError(f"sequence option {key!r} must be {wanted}, got {value!r}", path=path)
        out[key] = value
    return out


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


def _peak_rss_mib() -> float:
    return sum(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024


def run_info(cfg: Config, recon: Reconstruction, wall_s: float, backend: Backend) -> dict[str, Any]:
    """metrics.json's ``run`` entry: frame rates, peak memory, the config hash, untracked frames.

    Peak memory is this process's peak resident set plus that of the largest child it waited for (the
    mapping process): an upper bound of the run's, as the two peaks need not coincide. On a GPU,
    ``peak_gpu_mib`` is the most memory in use on it after a mapping or BA step (every process on the GPU;
    :attr:`~taichi_remix.mapping.online.OnlineMap.gpu_peak_bytes`); None on the CPU or without a map.

    Args:
        recon: the finished :class:`~taichi_remix.slam.Reconstruction`.
        wall_s: seconds of the whole frame loop (final mapping pass included).
    """
    n = len(recon.timestamps)
    flagged = recon.frontend.flagged()
    busy = recon.online_map.busy_s if recon.online_map is not None else 0.0
    gpu = recon.online_map.gpu_peak_bytes if recon.online_map is not None else None
    return {"frames": n, "wall_s": wall_s, "total_fps": n / wall_s if wall_s > 0 else None,
            "tracking_fps": n / recon.frontend_s if recon.frontend_s > 0 else None,
            "mapping_fps": n / busy if busy > 0 else None, "tracking_s": recon.frontend_s, "mapping_s": busy,
            "threaded": recon.threaded, "peak_rss_mib": _peak_rss_mib(),
            "peak_gpu_mib": gpu / 2**20 if gpu is not None else None,
            "arch": backend.arch, "threads": backend.threads, "config_hash": config_hash(cfg),
            "flagged_frames": {"count": len(flagged), "ranges": frame_ranges(flagged)},
            "depth_out_of_range": {"readings": sum(recon.frontend.out_of_range.values()),
                                   "frames": len(recon.frontend.out_of_range)}}
