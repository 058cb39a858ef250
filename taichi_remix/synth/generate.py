"""Writing a synthetic sequence in the TUM RGB-D layout, with its exact ground truth."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import Intrinsics, backproject
from ..io.atomic import write_text_atomic
from ..io.images import write_color, write_depth_png
from ..io.mesh import write_ply
from ..io.trajectory import write_tum
from .groundtruth import SurfacePoints, scene_mesh
from .layouts import SCENES
from .noise import in_range, kinect
from .raycast import Render, Renderer
from .scene import Scene
from .trajectory import MIN_CLEARANCE, camera_path

GENERATOR_VERSION = 1
DEPTH_SCALE = 5000.0  # TUM: units per metre in the 16-bit depth PNGs
FPS = 30.0
NOISE_MODELS = ("none", "kinect")
_MAX_DEPTH = 65535 / DEPTH_SCALE  # deeper surfaces cannot be written; they become missing


def intrinsics(width: int, height: int) -> Intrinsics:
    """The synthetic camera: a Kinect-like 525 px focal length at 640 px wide, centred."""
    f = 525.0 * width / 640.0
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def timestamp(i: int) -> str:
    """The TUM timestamp (seconds, as written in file names) of frame ``i``."""
    return f"{1.0 + i / FPS:.6f}"


def sequence_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent generators for the layout, the camera path and the sensor noise of ``seed``.

    Separate streams keep the poses of a seed the same whatever the noise model.
    """
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))  # type: ignore


def rebuild_scene(folder: Path) -> Scene:
    """The analytic scene behind a generated sequence (from its ``scene.json``), for exact distances.

    Raises:
        UserError: ``folder`` holds no readable ``scene.json`` of this generator.
    """
    meta_path = Path(folder) / "scene.json"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        name, seed = meta["scene"], int(meta["seed"])
    except (OSError, ValueError, KeyError, TypeError):
        raise UserError("not a synthetic sequence's scene.json", path=meta_path) from None
    if meta.get("version") != GENERATOR_VERSION or name not in SCENES:
        raise UserError(f"scene.json is from another generator version ({meta.get('version')})", path=meta_path)
    return SCENES[name](sequence_rngs(seed)[0])


def _check_args(out: Path, scene: str, frames: int, width: int, height: int, noise: str, seed: int) -> None:
    if scene not in SCENES:
        raise UserError(f"unknown scene '{scene}' (choose {', '.join(SCENES)})")
    if noise not in NOISE_MODELS:
        raise UserError(f"unknown noise model '{noise}' (choose {', '.join(NOISE_MODELS)})")
    if int(frames) != frames or frames < 1:
        raise UserError(f"frames must be a positive integer, got {frames}")
    if int(width) != width or int(height) != height or width < 16 or height < 16:
        raise UserError(f"image size must be at least 16x16 pixels, got {width}x{height}")
    if int(seed) != seed or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("output folder exists and is not empty", path=out)


def sensor_views(world: Scene, poses: np.ndarray, intr: Intrinsics, noise: str,
                 noise_rng: np.random.Generator) -> Iterator[tuple[Render, np.ndarray, np.ndarray, np.ndarray]]:
    """Render ``world`` at each pose as the sensor would see it.

    Yields:
        (the exact render, exact depth [H, W] within the sensor's range (0 elsewhere), the sensor's
        depth [H, W] metres, its colour [H, W, 3] in [0, 1]); with ``noise="kinect"`` the sensor's depth
        and colour carry Kinect-like noise, quantisation and dropouts.
    """
    renderer = Renderer(world, intr)
    for pose in poses:
        view = renderer.render(pose)
        exact = np.where(view.depth < _MAX_DEPTH, view.depth, 0.0)
        if noise == "kinect":
            depth, rgb = kinect(exact, view.rgb, noise_rng)
            exact = np.where(in_range(exact), exact, 0.0)
        else:
            depth, rgb = exact, view.rgb
        yield view, exact, depth, rgb


def _file_list(kind: str, title: str, stamps: list[str]) -> str:
    lines = [f"# {kind} images", f"# file: '{title}'", "# timestamp filename"]
    return "\n".join(lines + [f"{ts} {kind}/{ts}.png" for ts in stamps]) + "\n"


def generate(out: Path, scene: str = "room", frames: int = 100, width: int = 320, height: int = 240,
             noise: str = "none", seed: int = 0, progress: Callable[[int], None] | None = None) -> Path:
    """Render a synthetic RGB-D sequence into the new (or empty) folder ``out``.

    Writes ``rgb/`` and ``depth/`` PNGs frame by frame, then ``rgb.txt``, ``depth.txt``,
    ``groundtruth.txt`` (exact camera-to-world poses), ``calibration.txt`` (``fx fy cx cy``),
    ``gt_mesh.ply`` (the whole scene), ``gt_points.ply`` (the surface seen: noise-free depth of every
    frame within the sensor's range, one point per 1 cm voxel, with colours and normals) and
    ``scene.json`` (the parameters). World frame: z up, floor at z = 0, metres.

    Args:
        progress: called with the frame index after each frame is written.

    Returns:
        ``out``.

    Raises:
        UserError: unknown scene or noise model, fewer than 1 frame, an image smaller than 16x16,
            a negative seed, or ``out`` existing and not empty.
    """
    out = Path(out)
    _check_args(out, scene, frames, width, height, noise, seed)
    frames, width, height, seed = int(frames), int(width), int(height), int(seed)
    layout_rng, path_rng, noise_rng = sequence_rngs(seed)
    world = SCENES[scene](layout_rng)
    # A seed also moves the start along the loop; seed 0 starts where the layout intends.
    poses = camera_path(world, frames, path_rng, start=seed * 0.6180339887)
    clearance = float(world.sdf(poses[:, :3, 3]).min())
    if clearance < MIN_CLEARANCE:
        raise RuntimeError(f"synthetic path of '{scene}' seed {seed} passes {clearance:.3f} m from a surface")

    intr = intrinsics(width, height)
    surface = SurfacePoints(*world.bounds())
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    stamps = [timestamp(i) for i in range(frames)]
    views = sensor_views(world, poses, intr, noise, noise_rng)
    for i, (ts, pose, (view, exact, depth, rgb)) in enumerate(zip(stamps, poses, views)):
        write_color(out / "rgb" / f"{ts}.png", np.round(rgb * 255.0).astype(np.uint8))
        write_depth_png(out / "depth" / f"{ts}.png", depth, DEPTH_SCALE)
        seen = exact > 0
        surface.add(backproject(exact, intr, pose), view.rgb[seen], view.normals[seen])
        if progress is not None:
            progress(i)

    title = f"taichi-remix synthetic {scene}, seed {seed}"
    write_text_atomic(out / "rgb.txt", _file_list("rgb", title, stamps))
    write_text_atomic(out / "depth.txt", _file_list("depth", title, stamps))
    write_tum(out / "groundtruth.txt", np.array([float(ts) for ts in stamps]), poses)
    write_text_atomic(out / "calibration.txt", f"{intr.fx!r} {intr.fy!r} {intr.cx!r} {intr.cy!r}\n")
    verts, faces, colors, normals = scene_mesh(world)
    write_ply(out / "gt_mesh.ply", verts, faces, colors=colors, normals=normals)
    points, point_colors, point_normals = surface.arrays()
    write_ply(out / "gt_points.ply", points, colors=point_colors, normals=point_normals)
    meta = {"generator": "taichi_remix.synth", "version": GENERATOR_VERSION, "scene": scene, "frames": frames,
            "width": width, "height": height, "noise": noise, "seed": seed,
            "intrinsics": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy},
            "depth_scale": DEPTH_SCALE, "fps": FPS, "world": "z up, floor at z = 0, metres",
            "gt_points_voxel": surface.voxel}
    write_text_atomic(out / "scene.json", json.dumps(meta, indent=2) + "\n")
    return out
