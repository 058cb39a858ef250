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
@click.option("--residual", type=click.Choice(["on", "off"]), default=None,
              help="on: learn the mixed field (coarse grid + residual network) and mesh it into mesh.ply; "
                   "off: mesh.ply from the fine TSDF volume, no BA (the explicit result). "
                   "Default: residual.enabled of the config (on).")
@click.option("--ba", type=click.Choice(["none", "tba", "rba"]), default=None,
              help="Bundle adjustment beside mapping: residual pose MLP (rba), free per-keyframe poses "
                   "(tba) or none. Default: ba.mode of the config (rba).")
@click.option("--eval/--no-eval", "evaluate", default=True, show_default=True,
              help="Evaluate the run at the end (as taichi-remix eval with its defaults): metrics.json "
                   "and the pictures.")
@click.option("--gt-mesh", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Ground-truth mesh or point cloud for the evaluation (default: SEQ/gt_mesh.ply).")
@sequence_options
@config_options
@click.pass_context
def fuse(ctx: click.Context, seq: Path, poses: str, out: Path | None, residual: str | None, ba: str | None,
         evaluate: bool, gt_mesh: Path | None, preset: str | None, config_file: str | None,
         overrides: tuple[str, ...], **seq_options) -> None:
    """Reconstruct the RGB-D sequence SEQ into OUT: traj.txt (TUM, one pose per input frame, after
    bundle adjustment), traj_frontend.txt (the poses as tracked), mesh.ply (the mixed field; with
    --residual off the fine TSDF volume), mesh_coarse.ply (the coarse grid), config.yaml, tracking.csv
    (per-frame fitness, valid points, flags, final search size), timings.csv and, with the residual,
    mapping.csv (milliseconds and losses of every mapping and BA step) and checkpoint/residual.pt
    (network, optimiser and pose-model state), run.json (what the run read); then evaluates it like
    ``taichi-remix eval``: metrics.json (with timing and peak memory), trajectory.png, mesh_error.ply, views/.

    \b
    Example:
      taichi-remix synth demo --frames 60 && taichi-remix fuse demo --out runs/demo
    """
    import json

    import numpy as np
    from tqdm import tqdm

    from taichi_remix.backend import init_backend
    from taichi_remix.config import dataset_config_for, load_config, write_config
    from taichi_remix.errors import UserError, notice, warn
    from taichi_remix.eval.ate import ate
    from taichi_remix.eval.report import evaluate_run, summary
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.io.mesh import write_ply
    from taichi_remix.io.trajectory import write_tum
    from taichi_remix.run_folder import frame_ranges, ground_truth_mesh, make_run_dir, run_info, write_record
    from taichi_remix.slam import Reconstruction
    from taichi_remix.volume.mesh import extract_mesh

    sequence = open_from_options(str(seq), **seq_options)
    if poses == "gt" and not sequence.has_ground_truth:
        raise UserError("--poses gt needs ground-truth poses, and this sequence has none", path=seq)
    config_name = config_file or dataset_config_for(sequence.layout, sequence.path)
    flags = ([f"residual.enabled={residual == 'on'}"] if residual else []) + ([f"ba.mode={ba}"] if ba else [])
    cfg = load_config(preset, config_name, [*overrides, *flags])
    backend = init_backend(ctx.obj["arch"], ctx.obj["threads"])
    run = make_run_dir(out)
    write_record(run, seq, seq_options, command="fuse", poses=poses, preset=preset, config=config_name,
                 overrides=[*overrides, *flags])
    write_config(cfg, run / "config.yaml", header=f"taichi-remix fuse {seq} --poses {poses}\n"
                 f"preset {preset or 'default'}, config {config_name or 'none'}, overrides {list(overrides)}")
    gt = [(r.timestamp, r.gt_pose) for r in sequence.records if r.gt_pose is not None]
    gt_t, gt_T = (np.array([t for t, _ in gt]), np.array([T for _, T in gt])) if gt else (None, None)
    recon = Reconstruction(cfg, ground_truth=poses == "gt")
    mapping = recon.backend
    status: dict[str, str] = {}
    checkpoint = run / "checkpoint" / "residual.pt"
    if mapping is not None:
        mapping.checkpoint_path = checkpoint

    with tqdm(total=len(sequence), unit="frame", desc="fuse", file=sys.stderr, leave=False) as bar:
        def progress(report):
            bar.update(1)
            n = len(recon.frontend.frames)
            if report.losses:
                status["map"] = (f"map loss {report.losses['total']:.4f} "
                                 f"({mapping.ms_per_step('map'):.0f} ms/step)")
            if gt and poses == "tracked" and n % ATE_EVERY == 0 and n >= 3:
                try:
                    err = ate(recon.timestamps, recon.frontend_poses, gt_t, gt_T).rmse
                    status["ate"] = f"ATE {100 * err:.2f} cm"
                except ValueError:
                    pass
            lost = recon.frontend.lost_since
            status["lost"] = f"LOST since frame {lost}" if lost is not None else ""
            if n % ATE_EVERY == 0:
                flagged = len(recon.frontend.flagged())
                status["untracked"] = f"{flagged} untracked" if flagged else ""
            bar.set_postfix_str(", ".join(v for v in status.values() if v), refresh=False)

        recon.run(sequence, progress)
        elapsed = bar.format_dict["elapsed"]

    stamps = recon.timestamps
    write_tum(run / "traj.txt", stamps, recon.poses)
    write_tum(run / "traj_frontend.txt", stamps, recon.frontend_poses)
    fusion = recon.frontend.fusion
    if mapping is not None and mapping.field is not None:
        from taichi_remix.mapping.mesh import mixed_mesh

        fine = mixed_mesh(mapping.field)
        mapping.save(checkpoint)
        write_text_atomic(run / "mapping.csv", mapping.csv())
        click.echo(f"mapping: {mapping.steps('map')} steps, median {mapping.ms_per_step('map'):.0f} ms/step, "
                   f"then {mapping.steps('final')} final steps; "
                   f"BA ({cfg.ba.mode}): {mapping.steps('ba')} steps, median "
                   f"{mapping.ms_per_step('ba'):.0f} ms/step, {mapping.refused} keyframe re-fusions"
                   + (f"; worker overlap {100 * recon.overlap:.0f} %" if recon.threaded else ""))
    else:
        fine = extract_mesh(fusion.fine)
    write_ply(run / "mesh.ply", fine.vertices, fine.faces, fine.colors)
    coarse = extract_mesh(fusion.coarse.volume)
    write_ply(run / "mesh_coarse.ply", coarse.vertices, coarse.faces, coarse.colors)
    write_text_atomic(run / "timings.csv", fusion.timings_csv())
    n = len(stamps)
    fps = n / elapsed if elapsed > 0 else float("inf")
    tracking = poses == "tracked"
    click.echo(f"{'tracked and fused' if tracking else 'fused'} {n} frames at {fps:.1f} frames/s on {backend.arch}")
    flagged = recon.frontend.flagged()
    if tracking:
        write_text_atomic(run / "tracking.csv", recon.frontend.tracking_csv())
        if flagged:
            ranges = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in frame_ranges(flagged))
            warn(f"{len(flagged)} frame(s) could not be tracked and were not fused (frames {ranges}; poses "
                 f"interpolated across each gap); see {run / 'tracking.csv'}")
    elif flagged:
        warn(f"{len(flagged)} frame(s) without a ground-truth pose were not fused (first: frame {flagged[0]})")
    info = run_info(cfg, recon, elapsed, backend)
    if evaluate:
        if not gt:
            notice(f"{seq}: no ground-truth poses, so only the rendering metrics are computed")
        click.echo(summary(evaluate_run(run, sequence, ground_truth_mesh(seq, gt_mesh), run_info=info)))
    else:
        write_text_atomic(run / "metrics.json", json.dumps({"run": info}, indent=2) + "\n")
        if gt and tracking:
            result = ate(stamps, recon.poses, gt_t, gt_T)
            click.echo(f"ATE RMSE {100 * result.rmse:.2f} cm over {result.matched} frames")
    click.echo(f"wrote {run}: traj.txt, traj_frontend.txt, mesh.ply ({len(fine.faces)} faces), mesh_coarse.ply "
               f"({len(coarse.faces)} faces), config.yaml, run.json, metrics.json, timings.csv"
               + (", tracking.csv" if tracking else "")
               + (", mapping.csv, checkpoint/residual.pt" if mapping is not None and mapping.mapper else "")
               + (", trajectory.png, mesh_error.ply, views/" if evaluate else ""))
