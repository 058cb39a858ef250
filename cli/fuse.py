"""``taichi-remix fuse``: reconstruct a sequence into a run folder."""

import sys
from pathlib import Path

import click

from .options import config_options, open_from_options, sequence_options

ATE_EVERY = 10  # frames between running-ATE updates on the progress line


@click.command()
@click.argument("seq", type=click.Path(file_okay=False, path_type=Path))
@click.option("--poses", type=click.Choice(["tracked", "gt"]), default="tracked", show_default=True,
              help="Track every frame against the moving volume, or fuse at the ground-truth poses.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Run folder (default: a new timestamped folder under ./runs).")
@click.option("--residual", type=click.Choice(["on", "off"]), default="off", show_default=True,
              help="on: learn the mixed field (coarse grid + residual network, when residual.enabled) and "
                   "mesh it into mesh.ply; off: mesh.ply from the fine TSDF volume (the explicit result).")
@sequence_options
@config_options
@click.pass_context
def fuse(ctx: click.Context, seq: Path, poses: str, out: Path | None, residual: str, preset: str | None,
         config_file: str | None, overrides: tuple[str, ...], **seq_options) -> None:
    """Reconstruct the RGB-D sequence SEQ into OUT: traj.txt (TUM, one pose per input frame), mesh.ply
    (fine TSDF at the moving volume's voxel size, or with --residual on the mixed field),
    mesh_coarse.ply (the coarse grid), config.yaml, tracking.csv (per-frame fitness, valid points,
    flags, final search size), timings.csv and, with --residual on, checkpoint/residual.pt (network
    and optimiser state) and mapping.csv (milliseconds and loss of every mapping step).

    \b
    Example:
      taichi-remix synth demo --frames 60 && taichi-remix fuse demo --out runs/demo
    """
    import numpy as np
    from tqdm import tqdm

    from taichi_remix.backend import init_backend
    from taichi_remix.config import dataset_config_for, load_config, write_config
    from taichi_remix.errors import UserError, warn
    from taichi_remix.eval.ate import ate
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.io.mesh import write_ply
    from taichi_remix.io.trajectory import write_tum
    from taichi_remix.pipeline import ExplicitPipeline
    from taichi_remix.run_folder import make_run_dir
    from taichi_remix.volume.mesh import extract_mesh

    sequence = open_from_options(str(seq), **seq_options)
    if poses == "gt" and not sequence.has_ground_truth:
        raise UserError("--poses gt needs ground-truth poses, and this sequence has none", path=seq)
    config_name = config_file or dataset_config_for(sequence.layout, sequence.path)
    cfg = load_config(preset, config_name, overrides)
    backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
    run = make_run_dir(out)
    write_config(cfg, run / "config.yaml", header=f"taichi-remix fuse {seq} --poses {poses}\n"
                 f"preset {preset or 'default'}, config {config_name or 'none'}, overrides {list(overrides)}")
    gt = [(r.timestamp, r.gt_pose) for r in sequence.records if r.gt_pose is not None]
    gt_t, gt_T = (np.array([t for t, _ in gt]), np.array([T for _, T in gt])) if gt else (None, None)
    mapping_on = residual == "on" and cfg.residual.enabled
    if residual == "on" and not cfg.residual.enabled:
        warn("--residual on, but residual.enabled is false in the config: no mixed field is learned")
    mapping = None
    status = {}

    def show(bar):
        bar.set_postfix_str(", ".join(status.values()), refresh=False)

    def map_frame(frame, pose, bar):
        nonlocal mapping
        if not mapping_on:
            return
        if mapping is None:
            from taichi_remix.mapping.mapper import OnlineMapping

            mapping = OnlineMapping(cfg, (pipeline.fusion if pipeline else fusion_box[0]).coarse)
        losses = mapping.on_frame(frame, pose)
        every = cfg.system.checkpoint_every * cfg.mapping.keyframe_every  # checkpoint_every counts keyframes
        if mapping.mapper is not None and every > 0 and frame.index > 0 and frame.index % every == 0:
            mapping.mapper.save(run / "checkpoint" / "residual.pt")
        if losses is not None:
            status["map"] = f"map loss {losses['total']:.4f} ({mapping.ms_per_step:.0f} ms/step)"
            show(bar)

    fusion_box = []
    pipeline = None

    with tqdm(total=len(sequence), unit="frame", desc="fuse", file=sys.stderr, leave=False) as bar:
        if poses == "gt":
            fusion = _fuse_ground_truth(cfg, sequence, bar, fusion_box, map_frame)
            stamps = np.array([t.timestamp for t in fusion.timings])
            trajectory = np.array([r.gt_pose for r in sequence.records if r.gt_pose is not None])
        else:
            pipeline = ExplicitPipeline.from_config(cfg)

            def progress(tracked, frame):
                bar.update(1)
                if tracked.ok:
                    map_frame(frame, tracked.pose, bar)
                if gt and len(pipeline.frames) % ATE_EVERY == 0 and len(pipeline.frames) >= 3:
                    try:
                        err = ate(pipeline.timestamps, pipeline.poses, gt_t, gt_T).rmse
                        status["ate"] = f"ATE {100 * err:.2f} cm, flagged {len(pipeline.flagged())}"
                        show(bar)
                    except ValueError:
                        pass

            pipeline.run(sequence, progress)
            fusion, stamps, trajectory = pipeline.fusion, pipeline.timestamps, pipeline.poses
        elapsed = bar.format_dict["elapsed"]

    write_tum(run / "traj.txt", stamps, trajectory)
    if mapping is not None and mapping.field is not None:
        from taichi_remix.mapping.mesh import mixed_mesh

        fine = mixed_mesh(mapping.field)
        mapping.mapper.save(run / "checkpoint" / "residual.pt")
        write_text_atomic(run / "mapping.csv", mapping.csv())
        click.echo(f"mapping: {mapping.mapper.steps} steps, median {mapping.ms_per_step:.0f} ms/step, "
                   f"last loss {mapping.mapper.last.get('total', float('nan')):.5f}")
    else:
        fine = extract_mesh(fusion.fine)
    write_ply(run / "mesh.ply", fine.vertices, fine.faces, fine.colors)
    coarse = extract_mesh(fusion.coarse.volume)
    write_ply(run / "mesh_coarse.ply", coarse.vertices, coarse.faces, coarse.colors)
    write_text_atomic(run / "timings.csv", fusion.timings_csv())
    n = len(stamps)
    fps = n / elapsed if elapsed > 0 else float("inf")
    click.echo(f"{'tracked and fused' if pipeline else 'fused'} {n} frames at {fps:.1f} frames/s on "
               f"{backend.arch}")
    if pipeline is not None:
        write_text_atomic(run / "tracking.csv", pipeline.tracking_csv())
        flagged = pipeline.flagged()
        if flagged:
            warn(f"{len(flagged)} frame(s) could not be tracked and were not fused (first: frame {flagged[0]}); "
                 f"see {run / 'tracking.csv'}")
        if gt:
            result = ate(stamps, trajectory, gt_t, gt_T)
            click.echo(f"ATE RMSE {100 * result.rmse:.2f} cm over {result.matched} frames")
    click.echo(f"wrote {run}: traj.txt, mesh.ply ({len(fine.faces)} faces), mesh_coarse.ply "
               f"({len(coarse.faces)} faces), config.yaml, timings.csv"
               + (", tracking.csv" if pipeline is not None else "")
               + (", mapping.csv, checkpoint/residual.pt" if mapping is not None and mapping.mapper else ""))


def _fuse_ground_truth(cfg, sequence, bar, fusion_box, map_frame):
    from taichi_remix.fusion import KnownPoseFusion

    fusion = KnownPoseFusion.from_config(cfg)
    fusion_box.append(fusion)

    def progress(frame):
        bar.update(1)
        if frame.gt_pose is not None:
            map_frame(frame, frame.gt_pose, bar)

    fusion.fuse_ground_truth(sequence, progress=progress)
    return fusion
