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

from taichi_remix.errors import UserError
from taichi_remix.profiling import PROFILE, section
from taichi_remix.run_folder import CHECKPOINT, RECORD, RunFolder

from .options import (CONFIG_OPTIONS, SEQUENCE_OPTIONS, SectionedCommand, config_options, open_from_options,
                      sequence_options)

if TYPE_CHECKING:
    from collections.abc import Iterator

    from taichi_remix.backend import Backend
    from taichi_remix.config import Config
    from taichi_remix.io.frame import Frame, Sequence
    from taichi_remix.slam import Reconstruction

ATE_EVERY = 10  # frames between running-ATE updates on the progress line
# The progress line's ms/step is the median of this many latest mapping steps: the whole run's median, which
# the warm-up dominates, showed 204 ms/step through a full run whose steps beside tracking took 336 ms.
RECENT_STEPS = 20
RUN_SETTINGS = ("poses", "out", "residual", "ba", "preset", "config_file", "overrides", "dataset", "intrinsics",
                "depth_scale", "start", "stride", "max_frames", "tolerance")  # fixed by the run: not with --resume


@dataclass
class _Run:
    """What a fuse invocation works on."""

    folder: RunFolder
    sequence: Sequence
    sequence_path: Path
    cfg: Config
    recon: Reconstruction
    backend: Backend


@click.command(cls=SectionedCommand, sections=(
    ("Input", ("resume", *SEQUENCE_OPTIONS)),
    ("Method", ("poses", "residual", "ba", *CONFIG_OPTIONS)),
    ("Output", ("out", "force", "profile")),
    ("Evaluation", ("evaluate", "gt_mesh"))))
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
@click.option("--force", is_flag=True,
              help="Replace the previous run in --out (a folder with run.json); without it fuse refuses a "
                   "folder that is not empty.")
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
         ba: str | None, force: bool, resume: Path | None, evaluate: bool, gt_mesh: Path | None, profile: bool, preset: str | None,
         config_file: str | None, overrides: tuple[str, ...], **seq_options) -> None:
    """Reconstruct the RGB-D sequence SEQ into OUT: traj.txt (TUM, one pose per input frame, after
    bundle adjustment), traj_frontend.txt (the poses as tracked), mesh.ply (the mixed field; with
    --residual off the fine TSDF volume), mesh_coarse.ply (the coarse grid), config.yaml, run.json (what
    the run read), tracking.csv (per-frame fitness, valid points, flags, final search size, search
    iterations), timings.csv
    profile.csv (the time of every stage, see --profile) and, with the residual, mapping.csv
    (milliseconds and losses of every mapping and BA step); then evaluates it like
    taichi-remix eval: metrics.json (with timing and peak memory), trajectory.png, mesh_error.ply,
    views/.

    OUT must be new or empty (--force replaces a previous run there); one process at a time writes it.
    Every system.checkpoint_every keyframes or system.checkpoint_seconds the whole state goes to
    checkpoint/state.pt. Ctrl-C (or SIGTERM) stops after the current frame with a checkpoint and the
    trajectory so far, or ends the final mapping pass at the next step and writes every output from the
    state reached (twice aborts at once); --resume OUT continues from the last checkpoint (or starts
    the run over in OUT when it was killed before one).

    \b
    Examples:
      taichi-remix synth demo --frames 60 && taichi-remix fuse demo --out runs/demo --force
      taichi-remix fuse --resume runs/demo
    """
    if resume is None:
        if seq is None:
            raise click.UsageError("missing argument SEQ (or --resume RUN_DIR)")
        run = _new_run(ctx, seq, poses, out, force, residual, ba, preset, config_file, overrides, seq_options)
    else:
        given = [f"--{name.replace('_', '-')}" for name in RUN_SETTINGS
                 if ctx.get_parameter_source(name) == ParameterSource.COMMANDLINE]
        if given:
            raise click.UsageError(f"--resume continues the run with its own settings; drop {', '.join(given)}")
        run = _resumed_run(ctx, resume, seq)
    PROFILE.reset()
    try:
        with _stop_on_signals() as stop:
            try:
                finished = _stream(run, stop)
            except UserError:  # a frame that cannot be read: keep the frames done, then say what failed
                _write_partial(run, failed=True)
                raise
            if not finished:
                _write_partial(run)
                sys.exit(128 + stop.signal)
        _write_outputs(run, evaluate, gt_mesh)
        from taichi_remix.io.atomic import write_text_atomic

        write_text_atomic(run.folder.path / "profile.csv", PROFILE.csv())  # now with the mesh and the evaluation
        if profile:
            click.echo(f"where the time went ({run.recon.next_frame} frames; the mapping worker's sections "
                       f"overlap the frontend's):\n{PROFILE.table(run.recon.next_frame)}")
        if stop.signal is not None:
            steps = run.recon.online_map.final_steps_done if run.recon.online_map is not None else 0
            click.echo(f"taichi-remix: {signal.Signals(stop.signal).name} during the final mapping pass: it "
                       f"stopped after {steps} steps and every output holds the state reached", err=True)
            sys.exit(128 + stop.signal)
    finally:
        run.folder.release()


def _new_run(ctx: click.Context, seq: Path, poses: str, out: Path | None, force: bool, residual: str | None,
             ba: str | None, preset: str | None, config_file: str | None, overrides: tuple[str, ...],
             seq_options: dict[str, Any]) -> _Run:
    from taichi_remix.backend import init_backend
    from taichi_remix.config_checks import check_memory
    from taichi_remix.config_files import dataset_config_for, default_preset, load_config
    from taichi_remix.pose_source import PoseSource

    sequence = open_from_options(str(seq), **seq_options)
    PoseSource.of(poses).check(sequence)
    config_name = config_file or dataset_config_for(sequence.layout, sequence.path)
    flags = ([f"residual.enabled={residual == 'on'}"] if residual else []) + ([f"ba.mode={ba}"] if ba else [])
    cfg = load_config(preset, config_name, [*overrides, *flags])  # mistakes fail before Taichi starts
    check_memory(cfg, len(sequence), sequence.intrinsics.width, sequence.intrinsics.height)
    folder = RunFolder.create(out, force=force, inputs=(seq, sequence.path))  # and so does the folder's
    try:
        backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
        if preset is None and config_file is None:
            preset = default_preset(backend.arch)
            cfg = load_config(preset, config_name, [*overrides, *flags])
        folder.write_record(seq, seq_options, sequence.fingerprint(), command="fuse", poses=poses, preset=preset,
                            config=config_name, overrides=[*overrides, *flags])
        folder.write_config(cfg, header=f"taichi-remix fuse {seq} --poses {poses}\npreset {preset or 'default'}, "
                                        f"config {config_name or 'none'}, overrides {list(overrides)}")
        recon = folder.new_reconstruction(cfg, poses)
    except BaseException:
        folder.release()
        raise
    return _Run(folder, sequence, seq, cfg, recon, backend)


def _resumed_run(ctx: click.Context, path: Path, seq: Path | None) -> _Run:
    from taichi_remix.backend import init_backend
    from taichi_remix.errors import notice

    folder = RunFolder.open(path, write=True)
    try:
        seq_path = seq or folder.sequence_path
        sequence = open_from_options(str(seq_path), **folder.sequence_options())
        folder.check_sequence(sequence, seq_path)  # before Taichi starts
        backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
        recon = folder.resumed(sequence, seq_path)
        cfg = recon.cfg
        if seq is not None:
            folder.relocate_sequence(seq)  # eval finds the frames where they are now
    except BaseException:
        folder.release()
        raise
    notice(f"resuming {path} at frame {recon.next_frame} of {len(sequence)}")
    return _Run(folder, sequence, seq_path, cfg, recon, backend)


class _Stop:
    """The signal (SIGINT or SIGTERM) that asked the run to stop, None until one did."""

    signal: int | None = None

    def __call__(self) -> bool:
        return self.signal is not None


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _stop_on_signals():
    """While active, the first Ctrl-C or SIGTERM asks the run to stop (after the current frame, or at the
    next step of the final mapping pass); a second aborts."""
    stop = _Stop()

    def handler(signum, frame):
        if stop.signal is not None:
            raise KeyboardInterrupt
        stop.signal = signum
        click.echo(f"\ntaichi-remix: {signal.Signals(signum).name}: stopping after this frame or mapping step "
                   "(checkpoint and outputs so far); again aborts", err=True)

    try:
        previous = [signal.signal(s, handler) for s in STOP_SIGNALS]
    except ValueError:  # not the main thread: leave the signals alone
        yield stop
        return
    try:
        yield stop
    finally:
        for s, h in zip(STOP_SIGNALS, previous):
            signal.signal(s, h)


def _ground_truth(sequence: Sequence) -> tuple[Any, Any] | None:
    """(timestamps [N], poses [N, 4, 4]) of the frames with a ground-truth pose, or None."""
    import numpy as np

    gt = [(r.timestamp, r.gt_pose) for r in sequence.records if r.gt_pose is not None]
    return (np.array([t for t, _ in gt]), np.array([T for _, T in gt])) if gt else None


def _stream(run: _Run, should_stop: _Stop) -> bool:
    """Feed the frames from ``recon.next_frame`` on through the reconstruction; False when ``should_stop``
    stopped it before the last frame."""
    from taichi_remix.eval.ate import ate

    from .progress import messages_above, progress, show_now

    recon, sequence = run.recon, run.sequence
    truth = _ground_truth(sequence)
    status: dict[str, str] = {}
    first = recon.next_frame
    with progress(len(sequence), "fuse", "frame", initial=first) as bar, messages_above(bar):
        # a bar redraws every frame (a frame is slow); warnings print above it
        def on_frame(report):
            bar.update(1)
            n = recon.next_frame
            if report.losses:
                status["map"] = (f"map loss {report.losses['total']:.4f} "
                                 f"({recon.online_map.ms_per_step('map', RECENT_STEPS):.0f} ms/step)")
            if truth is not None and recon.pose_source.tracks and n % ATE_EVERY == 0 and n >= 3:
                try:
                    status["ate"] = f"ATE {100 * ate(recon.timestamps, recon.frontend_poses, *truth).rmse:.2f} cm"
                except ValueError:
                    pass
            lost = recon.frontend.lost_since
            was_lost = bool(status.get("lost"))
            status["lost"] = f"LOST since frame {lost}" if lost is not None else ""
            if n % ATE_EVERY == 0:
                flagged = len(recon.frontend.flagged())
                status["untracked"] = f"{flagged} untracked" if flagged else ""
            bar.set_postfix_str(", ".join(v for v in status.values() if v), refresh=False)
            if (lost is not None) != was_lost:
                show_now(bar)  # a log file gets the loss (and the recovery) when it happens

        final = []  # the final pass's own bar, once it starts

        def on_mapping(activity):
            if activity is not None and activity.label == "final pass":
                if not final:
                    bar.close()
                    final.append(progress(activity.total, "final mapping pass", "step", redraw_s=0.5))
                final[0].update(activity.done - final[0].n)
                if activity.done == activity.total:
                    final[0].close()
                return
            status["mapping"] = f"waiting for {activity}" if activity is not None else ""
            bar.set_postfix_str(", ".join(v for v in status.values() if v))

        frames = _readable_frames(sequence, first, run.cfg.system.max_unreadable_frames)
        return recon.run(frames, on_frame, checkpoint=run.folder.checkpoint, should_stop=should_stop,
                         on_mapping=on_mapping).finished


def _readable_frames(sequence: Sequence, first: int, limit: int) -> Iterator[Frame]:
    """The frames from ``first`` on, read ahead in a thread; one whose images cannot be read is replaced by a
    blank frame (a frame without depth) with a warning, and more than ``limit`` of them in a row raise the
    reader's error."""
    from taichi_remix.errors import UnreadableFrame, warn
    from taichi_remix.io.read_ahead import read_ahead

    in_a_row = 0
    for i, frame_at in enumerate(read_ahead(sequence.__getitem__, range(first, len(sequence))), start=first):
        try:
            frame = frame_at()
            in_a_row = 0
        except UnreadableFrame as e:
            in_a_row += 1
            if in_a_row > limit:
                raise
            warn(f"{e}: frame {i} skipped (fused as a frame without depth; {limit - in_a_row + 1} more in a "
                 "row stop the run, system.max_unreadable_frames)")
            frame = sequence.blank(i)
        yield frame


def _write_partial(run: _Run, failed: bool = False) -> None:
    """The trajectory of the frames done and, after a failure (a stop wrote one already), a checkpoint."""
    from taichi_remix.errors import notice

    run.folder.save_progress(run.recon)
    done = f"{run.recon.next_frame} of {len(run.sequence)} frames"
    where = run.folder.path
    if failed:
        wrote = "traj.txt, traj_frontend.txt"
        try:
            if run.recon.next_frame:
                run.recon.checkpoint(run.folder.checkpoint)
                wrote += f" and {CHECKPOINT}"
        except UserError:  # the failure itself was the checkpoint's: the previous one stays
            pass
        notice(f"stopped after {done}; wrote {wrote}; once the problem is fixed continue with: "
               f"taichi-remix fuse --resume {where}")
        return
    click.echo(f"taichi-remix: interrupted after {done}; wrote traj.txt, traj_frontend.txt and {CHECKPOINT}; "
               f"continue with: taichi-remix fuse --resume {where}", err=True)


def _write_outputs(run: _Run, evaluate: bool, gt_mesh: Path | None) -> None:
    import json

    from taichi_remix.errors import notice, warn
    from taichi_remix.eval.report import evaluate_run, summary
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.run_folder import frame_ranges, ground_truth_mesh, run_info

    recon, folder, mapping = run.recon, run.folder.path, run.recon.online_map
    if recon.mesh_source == "coarse":
        warn("the mixed field never started (no keyframe was mapped): mesh.ply is the coarse grid's mesh")
    written = run.folder.save_outputs(recon)
    if recon.mesh_source == "mixed":
        def steps(kind: str) -> str:
            n = mapping.steps(kind)
            return f"{n} steps" + (f", median {mapping.ms_per_step(kind):.0f} ms/step" if n else "")

        background = mapping.steps("background")
        click.echo(f"mapping: {steps('map')}" + (f", {steps('background')} between frames" if background else "")
                   + f", then {mapping.steps('final')} final steps; "
                   f"BA ({run.cfg.ba.mode}): {steps('ba')}, {mapping.reintegrated} keyframe re-integrations"
                   + (f"; worker overlap {100 * recon.overlap:.0f} %" if recon.threaded else ""))
    info = run_info(run.cfg, recon, recon.wall_s, run.backend)
    tracking = recon.pose_source.tracks
    click.echo(f"{'tracked and fused' if tracking else 'fused'} {info['frames']} frames at "
               f"{info['total_fps']:.2f} frames/s on {run.backend.arch}")
    flagged = recon.frontend.flagged()
    if flagged and tracking:
        ranges = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in frame_ranges(flagged))
        warn(f"{len(flagged)} frame(s) could not be tracked and were not fused (frames {ranges}; poses "
             f"interpolated across each gap); see {folder / 'tracking.csv'}")
    elif flagged:
        warn(f"{len(flagged)} frame(s) without a known pose were not fused (first: frame {flagged[0]})")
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
    names = [f"{name} ({len(mesh.faces)} faces)" if mesh is not None else name for name, mesh in written.items()]
    click.echo(f"wrote {folder}: {', '.join(names)}, {RunFolder.CONFIG}, {RECORD}, metrics.json"
               + (", trajectory.png, mesh_error.ply, views/" if evaluate else ""))
