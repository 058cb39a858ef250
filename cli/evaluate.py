"""``taichi-remix eval``: evaluate a finished run folder against the ground truth."""

from pathlib import Path

import click

from .options import open_from_options


@click.command("eval")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--gt", "gt_sequence", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Sequence folder with the ground truth (default: the sequence the run read, from run.json; "
                   "the run's reader options and frame selection are kept).")
@click.option("--gt-mesh", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Ground-truth mesh or point cloud (PLY) for the mesh metrics (default: gt_mesh.ply in the "
                   "sequence folder, if there is one).")
@click.option("--align-scale", is_flag=True, help="Align trajectories with scale (Umeyama) instead of rigidly.")
@click.option("--icp", is_flag=True, help="ICP-align each culled mesh onto the ground truth first.")
@click.option("--spacing", type=click.FloatRange(min=0.001), default=0.01, show_default=True,
              help="Metres between the surface samples the mesh metrics compare.")
@click.option("--cull-every", type=click.IntRange(min=1), default=5, show_default=True,
              help="Frames between the views that cull the meshes (frustum and depth).")
@click.option("--render-every", type=click.IntRange(min=1), default=10, show_default=True,
              help="Frames between the frames the rendering metrics use.")
@click.pass_context
def evaluate(ctx: click.Context, run_dir: Path, gt_sequence: Path | None, gt_mesh: Path | None,
             align_scale: bool, icp: bool, spacing: float, cull_every: int, render_every: int) -> None:
    """Evaluate the run folder RUN_DIR written by taichi-remix fuse: trajectory (ATE, RPE), meshes
    (accuracy, completion, completion ratio, F1 after culling) and renderings (PSNR, SSIM, depth L1).
    Writes RUN_DIR/metrics.json, trajectory.png, mesh_error.ply and views/, and prints a summary.
    """
    from taichi_remix.backend import init_backend
    from taichi_remix.eval.report import EvalOptions, evaluate_run, summary
    from taichi_remix.run_folder import RunFolder, ground_truth_mesh

    folder = RunFolder.open(run_dir)
    path = gt_sequence or folder.sequence_path
    sequence = open_from_options(str(path), **folder.sequence_options())
    init_backend(ctx.obj["arch"], ctx.obj["threads"])
    metrics = evaluate_run(run_dir, sequence, ground_truth_mesh(path, gt_mesh),
                           EvalOptions(align_scale, icp, spacing, cull_every, render_every))
    click.echo(summary(metrics))
    click.echo(f"wrote {run_dir / 'metrics.json'}")
