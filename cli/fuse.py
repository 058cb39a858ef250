"""``taichi-remix fuse``: reconstruct a sequence into a run folder (or continue an interrupted one)."""

from __future__ import annotations

import contextlib
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
from click.core import ParameterSource

from taichi_remix.profiling import PROFILE, section

from .options import config_options, open_from_options, sequence_options

if TYPE_CHECKING:
    from taichi_remix.backend import Backend
    from taichi_remix.config import Config
    from taichi_remix.io.frame import Sequence
    from taichi_remix.slam import Reconstruction

ATE_EVERY = 10  # frames between running-ATE updates on the progress line
CHECKPOINT = Path("checkpoint") / "state.pt"
RESIDUAL_STATE = Path("checkpoint") / "residual.pt"
RUN_SETTINGS = ("poses", "out", "residual", "ba", "preset", "config_file", "overrides", "dataset", "intrinsics",
                "depth_scale", "start", "stride", "max_frames", "tolerance")  # fixed by the run: not with --resume


@dataclass
class _Run:
    """What a fuse invocation works on."""

    folder: Path
    sequence: Sequence
    sequence_path: Path
    cfg: Config
    poses: str
    recon: Reconstruction
    backend: Backend


@click.command()
@click.argument("seq", required=False, type=click.Path(file_okay=False, path_type=Path))
@click.option("--poses", type=click.Choice(["tracked", "gt"]), default="tracked", show_default=True,
              help="Track every frame against the moving volume, or fuse at the ground-truth poses.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Run folder (default: a new timestamped folder under ./runs).")
@click.option("--residual", type=click.Choice(["on", "off"]), default=None,
              help="on: learn the mixed field (coarse grid + residual network) and mesh it into mesh.ply; "
                   "off: mesh.ply from the fine TSDF volume, no BA (the explicit result). "
                   "Default: residual.enabled of the config (on).")
@click.option("--ba", type=click.Choice(["none", "tba", "rba"]), default=None,
              help="Bundle adjustment beside mapping: residual pose MLP (rba), free per-keyframe poses "
                   "(tba) or none. Default: ba.mode of the config (rba).")
@click.option("--resume", type=click.Path(file_okay=False, path_type=Path), default=None, metavar="RUN_DIR",
              help="Continue the interrupted run in RUN_DIR from its last checkpoint, with its own sequence "
                   "(SEQ, when given, is where that sequence lives now), config and options.")
@click.option("--eval/--no-eval", "evaluate", default=True, show_default=True,
              help="Evaluate the run at the end (as taichi-remix eval with its defaults): metrics.json "
                   "and the pictures.")
@click.option("--gt-mesh", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Ground-truth mesh or point cloud for the evaluation (default: SEQ/gt_mesh.ply).")
@click.option("--profile", is_flag=True,
              help="Print where the run's time went (tracking, fusion, mapping, BA, by stage); "
                   "profile.csv holds the same table in every run.")
@sequence_options
@config_options
@click.pass_context
def fuse(ctx: click.Context, seq: Path | None, poses: str, out: Path | None, residual: str | None,
         ba: str | None, resume: Path | None, evaluate: bool, gt_mesh: Path | None, profile: bool, preset: str | None,
         config_file: str | None, overrides: tuple[str, ...], **seq_options) -> None:
    """Reconstruct the RGB-D sequence SEQ into OUT: traj.txt (TUM, one pose per input frame, after
    bundle adjustment), traj_frontend.txt (the poses as tracked), mesh.ply (the mixed field; with
    --residual off the fine TSDF volume), mesh_coarse.ply (the coarse grid), config.yaml, run.json (what
    the run read), tracking.csv (per-frame fitness, valid points, flags, final search size, search
    iterations), timings.csv
    profile.csv (the time of every stage, see --profile) and, with the residual, mapping.csv
    (milliseconds and losses of every mapping and BA step) and
    checkpoint/residual.pt (network, optimiser and pose-model state); then evaluates it like
    ``taichi-remix eval``: metrics.json (with timing and peak memory), trajectory.png, mesh_error.ply,
    views/.

    Every ``system.checkpoint_every`` keyframes the whole state goes to checkpoint/state.pt. Ctrl-C stops
    after the current frame with a checkpoint and the trajectory so far (Ctrl-C twice aborts at once);
    ``--resume OUT`` continues from the last checkpoint.

    \b
    Examples:
      taichi-remix synth demo --frames 60 && taichi-remix fuse demo --out runs/demo
      taichi-remix fuse --resume runs/demo
    """
    if resume is None:
        if seq is None:
            raise click.UsageError("missing argument SEQ (or --resume RUN_DIR)")
        run = _new_run(ctx, seq, poses, out, residual, ba, preset, config_file, overrides, seq_options)
    else:
        given = [f"--{name.replace('_', '-')}" for name in RUN_SETTINGS
                 if ctx.get_parameter_source(name) == ParameterSource.COMMANDLINE]
        if given:
            raise click.UsageError(f"--resume continues the run with its own settings; drop {', '.join(given)}")
        run = _resumed_run(ctx, resume, seq)
    PROFILE.reset()
    if not _stream(run):
        _write_partial(run)
        sys.exit(130)
    _write_outputs(run, evaluate, gt_mesh)
    from taichi_remix.io.atomic import write_text_atomic

    write_text_atomic(run.folder / "profile.csv", PROFILE.csv())  # now with the mesh and the evaluation
    if profile:
        click.echo(f"where the time went ({run.recon.next_frame} frames; the mapping worker's sections overlap "
                   f"the frontend's):\n{PROFILE.table(run.recon.next_frame)}")


def default_preset(arch: str) -> str:
    """The preset of a run that names neither --preset nor --config: lite on the CPU, full on a GPU.

    On 2 CPU cores the README's 60-frame room took 173 s with full and 102 s with lite, with the same
    mixed mesh (F1 0.899 against 0.898) and ATE (0.06 cm); full's extra mapping steps pay off where
    they are cheap.
    """
    return "lite" if arch == "cpu" else "full"


def _new_run(ctx: click.Context, seq: Path, poses: str, out: Path | None, residual: str | None, ba: str | None,
             preset: str | None, config_file: str | None, overrides: tuple[str, ...],
             seq_options: dict[str, Any]) -> _Run:
    from taichi_remix.backend import init_backend
    from taichi_remix.config_files import dataset_config_for, load_config, write_config
    from taichi_remix.errors import UserError
    from taichi_remix.run_folder import make_run_dir, write_record
    from taichi_remix.slam import Reconstruction

    sequence = open_from_options(str(seq), **seq_options)
    if poses == "gt" and not sequence.has_ground_truth:
        raise UserError("--poses gt needs ground-truth poses, and this sequence has none", path=seq)
    config_name = config_file or dataset_config_for(sequence.layout, sequence.path)
    flags = ([f"residual.enabled={residual == 'on'}"] if residual else []) + ([f"ba.mode={ba}"] if ba else [])
    cfg = load_config(preset, config_name, [*overrides, *flags])  # mistakes fail before Taichi starts
    backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
    if preset is None and config_file is None:
        preset = default_preset(backend.arch)
        cfg = load_config(preset, config_name, [*overrides, *flags])
    folder = make_run_dir(out)
    write_record(folder, seq, seq_options, command="fuse", poses=poses, preset=preset, config=config_name,
                 overrides=[*overrides, *flags])
    write_config(cfg, folder / "config.yaml", header=f"taichi-remix fuse {seq} --poses {poses}\n"
                 f"preset {preset or 'default'}, config {config_name or 'none'}, overrides {list(overrides)}")
    return _Run(folder, sequence, seq, cfg, poses, Reconstruction(cfg, ground_truth=poses == "gt"), backend)


def _resumed_run(ctx: click.Context, folder: Path, seq: Path | None) -> _Run:
    from taichi_remix.backend import init_backend
    from taichi_remix.config_files import load_config
    from taichi_remix.errors import UserError, notice
    from taichi_remix.run_folder import read_record
    from taichi_remix.slam import Reconstruction

    record = read_record(folder)
    checkpoint = folder / CHECKPOINT
    if not checkpoint.is_file():
        raise UserError("no checkpoint to resume from (checkpoints are written every "
                        "system.checkpoint_every keyframes and on Ctrl-C); run fuse again", path=folder)
    options = dict(record["sequence"]["options"])
    if options.get("intrinsics") is not None:
        options["intrinsics"] = tuple(options["intrinsics"])
    path = seq or Path(record["sequence"]["path"])
    sequence = open_from_options(str(path), **options)
    cfg = load_config(config=folder / "config.yaml")
    backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
    try:
        recon = Reconstruction.restore(checkpoint)
    except Exception as e:  # noqa: BLE001 - torch.load and unpickling raise many types for a damaged file
        raise UserError(f"unreadable checkpoint ({type(e).__name__}: {e})", path=checkpoint) from None
    if recon.next_frame > len(sequence):
        raise UserError(f"the checkpoint is at frame {recon.next_frame} but the sequence has only "
                        f"{len(sequence)} frames", path=path)
    notice(f"resuming {folder} at frame {recon.next_frame} of {len(sequence)}")
    return _Run(folder, sequence, path, cfg, record.get("poses", "tracked"), recon, backend)


@contextlib.contextmanager
def _stop_on_interrupt():
    """While active, the first Ctrl-C asks the run to stop after the current frame; a second aborts."""
    requested: list[bool] = []

    def handler(signum, frame):
        if requested:
            raise KeyboardInterrupt
        requested.append(True)
        click.echo("\ntaichi-remix: stopping after this frame (checkpoint and trajectory so far); "
                   "Ctrl-C again aborts", err=True)

    try:
        previous = signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread: leave Ctrl-C alone
        yield lambda: False
        return
    try:
        yield lambda: bool(requested)
    finally:
        signal.signal(signal.SIGINT, previous)


def _ground_truth(sequence: Sequence) -> tuple[Any, Any] | None:
    """(timestamps [N], poses [N, 4, 4]) of the frames with a ground-truth pose, or None."""
    import numpy as np

    gt = [(r.timestamp, r.gt_pose) for r in sequence.records if r.gt_pose is not None]
    return (np.array([t for t, _ in gt]), np.array([T for _, T in gt])) if gt else None


def _stream(run: _Run) -> bool:
    """Feed the frames from ``recon.next_frame`` on through the reconstruction; False when interrupted."""
    from tqdm import tqdm

    from taichi_remix.eval.ate import ate

    recon, sequence = run.recon, run.sequence
    truth = _ground_truth(sequence)
    status: dict[str, str] = {}
    first = recon.next_frame
    with tqdm(total=len(sequence), initial=first, unit="frame", desc="fuse", file=sys.stderr, leave=False,
              mininterval=0) as bar, _stop_on_interrupt() as should_stop:  # every frame: a frame is slow
        def progress(report):
            bar.update(1)
            n = recon.next_frame
            if report.losses:
                status["map"] = (f"map loss {report.losses['total']:.4f} "
                                 f"({recon.backend.ms_per_step('map'):.0f} ms/step)")
            if truth is not None and run.poses == "tracked" and n % ATE_EVERY == 0 and n >= 3:
                try:
                    status["ate"] = f"ATE {100 * ate(recon.timestamps, recon.frontend_poses, *truth).rmse:.2f} cm"
                except ValueError:
                    pass
            lost = recon.frontend.lost_since
            status["lost"] = f"LOST since frame {lost}" if lost is not None else ""
            if n % ATE_EVERY == 0:
                flagged = len(recon.frontend.flagged())
                status["untracked"] = f"{flagged} untracked" if flagged else ""
            bar.set_postfix_str(", ".join(v for v in status.values() if v), refresh=False)

        final = []  # the final pass's own bar, once it starts

        def on_backend(activity):
            if activity is not None and activity.label == "final pass":
                if not final:
                    bar.close()
                    final.append(tqdm(total=activity.total, unit="step", desc="final mapping pass", file=sys.stderr,
                                      leave=False, mininterval=0.5))
                final[0].update(activity.done - final[0].n)
                if activity.done == activity.total:
                    final[0].close()
                return
            status["backend"] = f"waiting for {activity}" if activity is not None else ""
            bar.set_postfix_str(", ".join(v for v in status.values() if v))

        frames = (sequence[i] for i in range(first, len(sequence)))
        return recon.run(frames, progress, checkpoint=run.folder / CHECKPOINT, should_stop=should_stop,
                         on_backend=on_backend)


def _write_trajectories(run: _Run) -> None:
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.io.trajectory import write_tum

    recon = run.recon
    write_tum(run.folder / "traj.txt", recon.timestamps, recon.poses)
    write_tum(run.folder / "traj_frontend.txt", recon.timestamps, recon.frontend_poses)
    write_text_atomic(run.folder / "timings.csv", recon.frontend.fusion.timings_csv())
    write_text_atomic(run.folder / "profile.csv", PROFILE.csv())
    if run.poses == "tracked":
        write_text_atomic(run.folder / "tracking.csv", recon.frontend.tracking_csv())


def _write_partial(run: _Run) -> None:
    _write_trajectories(run)
    click.echo(f"taichi-remix: interrupted after {run.recon.next_frame} of {len(run.sequence)} frames; wrote "
               f"traj.txt, traj_frontend.txt and {CHECKPOINT}; continue with: taichi-remix fuse --resume "
               f"{run.folder}", err=True)


def _write_outputs(run: _Run, evaluate: bool, gt_mesh: Path | None) -> None:
    import json

    from taichi_remix.errors import notice, warn
    from taichi_remix.eval.report import evaluate_run, summary
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.io.mesh import write_ply
    from taichi_remix.run_folder import frame_ranges, ground_truth_mesh, run_info
    from taichi_remix.volume.mesh import extract_mesh

    recon, folder, mapping = run.recon, run.folder, run.recon.backend
    _write_trajectories(run)
    fusion = recon.frontend.fusion
    if mapping is not None and mapping.field is not None:
        from taichi_remix.mapping.mesh import mixed_mesh

        with section("mesh"):
            fine = mixed_mesh(mapping.field)
        mapping.save(folder / RESIDUAL_STATE)
        write_text_atomic(folder / "mapping.csv", mapping.csv())
        click.echo(f"mapping: {mapping.steps('map')} steps, median {mapping.ms_per_step('map'):.0f} ms/step, "
                   f"then {mapping.steps('final')} final steps; "
                   f"BA ({run.cfg.ba.mode}): {mapping.steps('ba')} steps, median "
                   f"{mapping.ms_per_step('ba'):.0f} ms/step, {mapping.refused} keyframe re-fusions"
                   + (f"; worker overlap {100 * recon.overlap:.0f} %" if recon.threaded else ""))
    elif fusion.fine is not None:
        with section("mesh"):
            fine = extract_mesh(fusion.fine)
    else:
        warn("the mixed field never started (no keyframe was mapped): mesh.ply is the coarse grid's mesh")
        fine = extract_mesh(fusion.coarse.volume)
    write_ply(folder / "mesh.ply", fine.vertices, fine.faces, fine.colors, fine.normals)
    coarse = extract_mesh(fusion.coarse.volume)
    write_ply(folder / "mesh_coarse.ply", coarse.vertices, coarse.faces, coarse.colors, coarse.normals)
    info = run_info(run.cfg, recon, recon.wall_s, run.backend)
    tracking = run.poses == "tracked"
    click.echo(f"{'tracked and fused' if tracking else 'fused'} {info['frames']} frames at "
               f"{info['total_fps']:.2f} frames/s on {run.backend.arch}")
    flagged = recon.frontend.flagged()
    if flagged and tracking:
        ranges = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in frame_ranges(flagged))
        warn(f"{len(flagged)} frame(s) could not be tracked and were not fused (frames {ranges}; poses "
             f"interpolated across each gap); see {folder / 'tracking.csv'}")
    elif flagged:
        warn(f"{len(flagged)} frame(s) without a ground-truth pose were not fused (first: frame {flagged[0]})")
    if evaluate:
        with section("evaluation"):
            metrics = evaluate_run(folder, run.sequence, ground_truth_mesh(run.sequence_path, gt_mesh), run_info=info)
        click.echo(summary(metrics))
    else:
        write_text_atomic(folder / "metrics.json", json.dumps({"run": info}, indent=2) + "\n")
        truth = _ground_truth(run.sequence)
        if tracking and truth is not None:
            from taichi_remix.eval.ate import ate

            try:
                result = ate(recon.timestamps, recon.poses, *truth)
                click.echo(f"ATE RMSE {100 * result.rmse:.2f} cm over {result.matched} frames")
            except ValueError as e:
                notice(f"no ATE ({e})")
    click.echo(f"wrote {folder}: traj.txt, traj_frontend.txt, mesh.ply ({len(fine.faces)} faces), mesh_coarse.ply "
               f"({len(coarse.faces)} faces), config.yaml, run.json, metrics.json, timings.csv, profile.csv"
               + (", tracking.csv" if tracking else "")
               + (f", mapping.csv, {RESIDUAL_STATE}" if mapping is not None and mapping.mapper else "")
               + (", trajectory.png, mesh_error.ply, views/" if evaluate else ""))
