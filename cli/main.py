"""The ``taichi-remix`` command: a click group whose user errors print as one line with exit code 2.

Heavy modules (taichi, torch, the readers) are imported inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from taichi_remix import __version__
from taichi_remix.errors import UserError, show_messages

from .evaluate import evaluate
from .fuse import fuse
from .options import config_options, open_from_options, sequence_options
from .progress import progress

EXIT_USER_ERROR = 2


class RemixGroup(click.Group):
    """A group that turns user mistakes into ``taichi-remix: error: ...`` and exit code 2."""

    def main(self, *args, **kwargs):  # type: ignore[override]
        kwargs["standalone_mode"] = False
        try:
            code = super().main(*args, **kwargs)
        except (click.ClickException, UserError) as e:
            message = e.format_message() if isinstance(e, click.ClickException) else str(e)
            click.echo(f"taichi-remix: error: {' '.join(message.split())}", err=True)
            sys.exit(EXIT_USER_ERROR)
        except (click.Abort, KeyboardInterrupt):
            click.echo("taichi-remix: interrupted", err=True)
            sys.exit(130)
        sys.exit(code if isinstance(code, int) else 0)


@click.group(cls=RemixGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="taichi-remix")
@click.option("--arch", type=click.Choice(["auto", "cpu", "cuda"]), envvar="TAICHI_REMIX_ARCH",
              default="auto", show_default=True, help="Taichi backend (env TAICHI_REMIX_ARCH).")
@click.option("--threads", type=click.IntRange(min=1), envvar="TAICHI_REMIX_THREADS", default=None,
              help="CPU threads for Taichi and torch (env TAICHI_REMIX_THREADS; default every core).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors: no notices, no progress.")
@click.option("-v", "--verbose", is_flag=True, help="Also lines of detail (Taichi's start-up, ...).")
@click.pass_context
def cli(ctx: click.Context, arch: str, threads: int | None, quiet: bool, verbose: bool) -> None:
    """Online RGB-D dense reconstruction (RemixFusion) on a laptop CPU or a CUDA GPU.

    \b
    Examples:
      taichi-remix synth demo --frames 60          # write a synthetic TUM-layout sequence
      taichi-remix info demo                        # what a sequence folder holds
      taichi-remix fuse demo --out run              # track, fuse, write traj.txt and meshes
      taichi-remix config --preset lite --set tracking.iterations=8
    """
    if quiet and verbose:
        raise click.UsageError("-q/--quiet and -v/--verbose contradict each other")
    show_messages(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)
    ctx.obj = {"arch": arch, "threads": threads}


@cli.command()
@click.argument("seq", type=click.Path(file_okay=False, path_type=Path))
@sequence_options
@click.option("--probe-frames", type=click.IntRange(min=1), default=3, show_default=True,
              help="Frames read to report the depth range.")
def info(seq: Path, probe_frames: int, **options) -> None:
    """Describe the RGB-D sequence in folder SEQ: layout, frames, resolution, intrinsics, depth range."""
    from taichi_remix.io.inspect import describe

    sequence = open_from_options(str(seq), **options)
    for key, value in describe(sequence, probe_frames):
        click.echo(f"{key:<13} {value}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--scene", default="room", show_default=True, help="Procedural scene (room, apartment, hall: a deep hall, median depth above 3 m).")
@click.option("--frames", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--width", type=click.IntRange(min=16), default=320, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=240, show_default=True)
@click.option("--noise", type=click.Choice(["none", "kinect"]), default="none", show_default=True,
              help="Depth noise model: exact depth, or Kinect-like noise, quantisation and dropouts.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--force", is_flag=True, help="Replace OUT if it holds an earlier synthetic sequence.")
def synth(out: Path, scene: str, frames: int, width: int, height: int, noise: str, seed: int,
          force: bool) -> None:
    """Write a synthetic RGB-D sequence (TUM layout, exact ground truth) to the new folder OUT."""
    import shutil

    from taichi_remix.synth import SCENES, generate

    if scene not in SCENES:
        raise click.BadParameter(f"unknown scene '{scene}' (choose {', '.join(SCENES)})", param_hint="--scene")
    if force and out.is_dir() and any(out.iterdir()):
        if not (out / "scene.json").is_file():
            raise UserError("--force replaces only an earlier synthetic sequence (no scene.json here)",
                            path=out)
        shutil.rmtree(out)
    with progress(frames, f"synth {scene}", "frame") as bar:
        generate(out, scene=scene, frames=frames, width=width, height=height, noise=noise, seed=seed,
                 progress=lambda i: bar.update(1))
    click.echo(f"wrote {frames} frames of '{scene}' ({width}x{height}, noise {noise}) to {out}")


@cli.command()
@config_options
def config(preset: str | None, config_file: str | None, overrides: tuple[str, ...]) -> None:
    """Print the resolved configuration, each value with its meaning."""
    from taichi_remix.config_files import format_config, load_config

    cfg = load_config(preset, config_file, overrides)
    click.echo(format_config(cfg, header=f"preset {preset or 'default'}, config {config_file or 'none'}"),
               nl=False)


@cli.command()
@click.pass_context
def backend(ctx: click.Context) -> None:
    """Initialise Taichi with --arch/--threads and report what it runs on: the arch, threads, kernel cache,
    the processor or GPU with its memory, and torch's device."""
    from taichi_remix.backend import device_summary, init_backend

    b = init_backend(ctx.obj["arch"], ctx.obj["threads"])
    click.echo(f"arch {b.arch} (requested {b.requested}), {b.threads} threads, kernel cache {b.cache_dir}; "
               f"{device_summary(b)}")


cli.add_command(fuse)
cli.add_command(evaluate)


def main() -> None:
    """Console-script entry point."""
    cli(prog_name="taichi-remix")
