"""Click options shared by the commands that read a sequence."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

LAYOUT_CHOICES = ("tum", "3dmatch", "7scenes", "replica", "scannet", "generic")


def _parse_intrinsics(ctx: click.Context, param: click.Parameter, value: str | None):
    if value is None:
        return None
    try:
        numbers = tuple(float(x) for x in value.split(","))
    except ValueError:
        numbers = ()
    if len(numbers) != 4:
        raise click.BadParameter(f"expected fx,fy,cx,cy (four numbers), got '{value}'")
    return numbers


def sequence_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """--dataset, --intrinsics, --depth-scale, --start, --stride, --max-frames, --tolerance,
    --sort-timestamps."""
    options = [
        click.option("--dataset", type=click.Choice(LAYOUT_CHOICES), default=None,
                     help="Layout of SEQ (default: detected from its files)."),
        click.option("--intrinsics", callback=_parse_intrinsics, default=None, metavar="FX,FY,CX,CY",
                     help="Camera intrinsics in pixels, overriding the sequence's calibration."),
        click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Depth units per metre in 16-bit images (default per layout: TUM 5000, "
                          "Replica 6553.5, others 1000)."),
        click.option("--start", type=click.IntRange(min=0), default=0, show_default=True,
                     help="First frame to use."),
        click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Use every N-th frame."),
        click.option("--max-frames", type=click.IntRange(min=1), default=None,
                     help="Use at most this many frames."),
        click.option("--tolerance", type=click.FloatRange(min=0), default=0.02, show_default=True,
                     help="Max time difference in seconds when associating TUM colour, depth and poses."),
        click.option("--sort-timestamps", is_flag=True,
                     help="Sort TUM list files whose timestamps go backwards (default: keep the file's "
                          "order, the recording's)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def open_from_options(path: str, dataset: str | None, intrinsics, depth_scale: float | None, start: int,
                      stride: int, max_frames: int | None, tolerance: float, sort_timestamps: bool):
    """Open a sequence with the values of :func:`sequence_options` and check its first frames
    (:func:`~taichi_remix.io.preflight.preflight`), so that bad files fail before any work starts."""
    from taichi_remix.io.preflight import preflight
    from taichi_remix.io.sequence import open_sequence

    sequence = open_sequence(path, dataset=dataset, intrinsics=intrinsics, depth_scale=depth_scale,
                             start=start, stride=stride, max_frames=max_frames, tolerance=tolerance,
                             sort_timestamps=sort_timestamps)
    preflight(sequence)
    return sequence


def config_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """--preset, --config, --set."""
    options = [
        click.option("--preset", type=click.Choice(["full", "lite"]), default=None,
                     help="Preset beneath the config file (default: the one it inherits from; for fuse with "
                          "neither --preset nor --config: lite on the CPU, full on a GPU)."),
        click.option("--config", "config_file", default=None, metavar="NAME|FILE",
                     help="A packaged config (replica, tum, scannet, 3dmatch, building, synthetic) or a YAML "
                          "file (default for fuse: the one for the sequence's layout)."),
        click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                     help="Override one config value (repeatable), e.g. --set tracking.iterations=11."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


class SectionedCommand(click.Command):
    """A command whose ``--help`` lists its options under headings: ``sections`` is a sequence of (heading,
    parameter names); options in no section come last, under "Other options"."""

    def __init__(self, *args: Any, sections: tuple[tuple[str, tuple[str, ...]], ...] = (), **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.sections = sections

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        records = {p.name: p.get_help_record(ctx) for p in self.get_params(ctx) if isinstance(p, click.Option)}
        placed: set[str] = set()
        for heading, names in self.sections:
            rows = [records[n] for n in names if records.get(n)]
            placed.update(names)
            if rows:
                with formatter.section(heading):
                    formatter.write_dl(rows)
        rest = [r for n, r in records.items() if r and n not in placed]
        if rest:
            with formatter.section("Other options"):
                formatter.write_dl(rest)


SEQUENCE_OPTIONS = ("dataset", "intrinsics", "depth_scale", "start", "stride", "max_frames", "tolerance",
                    "sort_timestamps")
"""Parameter names of :func:`sequence_options`."""
CONFIG_OPTIONS = ("preset", "config_file", "overrides")
"""Parameter names of :func:`config_options`."""
