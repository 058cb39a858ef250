"""``taichi-remix fuse``: reconstruct a sequence into a run folder."""

import sys
from pathlib import Path

import click

from .options import config_options, open_from_options, sequence_options


@click.command()
@click.argument("seq", type=click.Path(file_okay=False, path_type=Path))
@click.option("--poses", type=click.Choice(["gt"]), default="gt", show_default=True,
              help="Where camera poses come from: the sequence's ground truth.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Run folder (default: a new timestamped folder under ./runs).")
@sequence_options
@config_options
@click.pass_context
def fuse(ctx: click.Context, seq: Path, poses: str, out: Path | None, preset: str | None,
         config_file: str | None, overrides: tuple[str, ...], **seq_options) -> None:
    """Fuse the RGB-D sequence SEQ into meshes: OUT/mesh.ply (fine TSDF at the moving volume's voxel
    size), OUT/mesh_coarse.ply (the coarse grid), OUT/config.yaml and OUT/timings.csv.

    \b
    Example:
      taichi-remix synth demo --frames 60 && taichi-remix fuse demo --poses gt --out runs/demo
    """
    from tqdm import tqdm

    from taichi_remix.backend import init_backend
    from taichi_remix.config import dataset_config_for, load_config, write_config
    from taichi_remix.errors import UserError
    from taichi_remix.fusion import KnownPoseFusion
    from taichi_remix.io.atomic import write_text_atomic
    from taichi_remix.io.mesh import write_ply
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
    fusion = KnownPoseFusion.from_config(cfg)
    with tqdm(total=len(sequence), unit="frame", desc="fuse", file=sys.stderr, leave=False) as bar:
        fusion.fuse_ground_truth(sequence, progress=lambda frame: bar.update(1))
        elapsed = bar.format_dict["elapsed"]
    fine = extract_mesh(fusion.fine)
    write_ply(run / "mesh.ply", fine.vertices, fine.faces, fine.colors)
    coarse = extract_mesh(fusion.coarse.volume)
    write_ply(run / "mesh_coarse.ply", coarse.vertices, coarse.faces, coarse.colors)
    write_text_atomic(run / "timings.csv", fusion.timings_csv())
    fps = len(fusion.timings) / elapsed if elapsed > 0 else float("inf")
    fine_mem, coarse_mem = fusion.fine.memory(), fusion.coarse.volume.memory()
    click.echo(f"fused {len(fusion.timings)} frames at {fps:.1f} frames/s on {backend.arch} "
               f"(fine {fine_mem.blocks} blocks, {fine_mem.bytes / 2**20:.0f} MiB; coarse {coarse_mem.blocks} "
               f"blocks, {coarse_mem.bytes / 2**20:.1f} MiB)")
    click.echo(f"wrote {run}/mesh.ply ({len(fine.faces)} faces), mesh_coarse.ply ({len(coarse.faces)} faces), "
               "config.yaml, timings.csv")
