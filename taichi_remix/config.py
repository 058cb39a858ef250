"""Run configuration: one dataclass per section, with a docstring per field.

The defaults are the paper's parameters, so the ``full`` preset changes nothing. Presets, dataset YAML
files and ``--set`` overrides are read and written by :mod:`.config_files`.
"""

from __future__ import annotations

import ast
import functools
import inspect
import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass
class TrackingConfig:
    """Randomized optimization (particle swarm template) against the moving volume."""

    iterations: int = 20
    """Iterations of the randomized search per frame (N_ro; 11 in lite)."""
    pst_sizes: tuple[int, ...] = (10240, 3072, 1024)
    """Particle-swarm-template sizes, cycled by iteration k as pst_sizes[k % len]."""
    pixel_strides: tuple[int, ...] = (32, 16, 8)
    """Pixel strides of the frame points scored per iteration (at 640 px width, scaled), cycled like pst_sizes."""
    check_stride: int = 8
    """Pixel stride (at 640 px width) of the points a result is judged by (convergence, fitness, flags) and
    refined on."""
    templates_per_size: int = 3
    """Distinct templates of each size, rotated across iterations."""
    init_search_size: float = 0.02
    """Start size of the search per dimension (s_i; metres for translation, quaternion units for rotation)."""
    scale_coefficient: float = 0.09
    """s_c in the search-size update s = s_c * f_mean * s_hat + min_search_size."""
    min_search_size: float = 1e-3
    """Additive floor of the search size per dimension."""
    max_advanced: int = 200
    """At most this many improving particles (template order) form the advanced set."""
    drop_sigmas: float = 3.0
    """Stop scoring a particle once the points scored so far (in a fixed random order) show it worse than the
    current pose by this many standard errors of their paired difference (0 = score every particle to the
    end or to its exact bound; :mod:`~taichi_remix.tracking.score`)."""
    constant_velocity: bool = False
    """Start each frame from the constant-velocity prediction instead of the previous pose."""
    max_depth: float = 0.0
    """Depth cut-off in metres for the tracked pixels (0 = none; the authors' ``cut_dist``)."""
    min_normal_cos: float = 0.0
    """Track only pixels whose surface normal is within acos(this) of the viewing ray (0 = any)."""
    edge_jump: float = math.inf
    """Skip pixels on depth edges: a neighbour 2 px away differs by more than this fraction of the
    depth per pixel (inf = keep them)."""
    noise_weights: bool = True
    """Weight each tracked point by 1 / sigma(z) of ``sensor.depth_sigma`` (near points count more; the
    volume's own error, voxel / sqrt(12), is added in quadrature), in the search, its check points and the
    refinement alike. Kinect v1 noise at 4-5 m exceeds the 3 cm truncation, and unweighted far points
    outvoted the near ones on the deep hall (no effect where ``depth_sigma`` is zero, e.g. Replica)."""
    lost_point_cost: float = 1.0
    """A point a candidate pose moves off the observed voxels counts as this many fully truncated ones.
    1 lags behind the motion by about 6 % (new content is unobserved at the true pose); 0 let a search
    from 5 cm off push the frame off the map (tests/test_tracking_tracker.py)."""
    min_valid_points: int = 50
    """A frame with fewer valid sampled depth points than this is flagged as untracked."""
    initial_noise_floor: float = 0.3
    """Noise floor assumed before any frame was tracked (mean |TSDF|, truncation units)."""
    flag_level: float = 0.5
    """Flag a frame whose fitness lies this far from the noise floor towards 1 (a complete misfit)."""
    noise_floor_frames: int = 30
    """The noise floor is the median fitness of this many recent well-tracked frames."""
    early_stop: bool = True
    """Stop the search before ``iterations`` once it converged (the paper always runs all of them)."""
    stop_gain: float = 0.01
    """An iteration gains when it lowers the best fitness of the frame's check points by this fraction."""
    stop_patience: int = 2
    """Converged: this many iterations in a row gained nothing."""
    refine_iterations: int = 10
    """Gauss-Newton steps on the trilinear TSDF after the search (sub-voxel accuracy; 0 = off)."""
    photometric_weight: float = 0.1
    """Weight of the grey-level residuals against the previous frame in that refinement (0 = off): they
    see the motions a depth fit cannot (a textured floor under walls beyond the sensor's precision: a
    sideways shift and a yaw the TSDF fit of the deep hall could not tell apart)."""
    coarse_stage_level: float = 0.5
    """Search the coarse grid too when the start pose or the result fits this far from the noise floor
    towards 1."""
    settled_level: float = 0.1
    """... except when only the start fits that badly and the result already fits within this level of the
    noise floor (once there is one): the fine search then found the surface. On the noise-free deep hall
    fast motion left 51 of 120 starts above the coarse stage's level with results at 0.07-0.15 (the floor
    0.09), and the coarse stage found the same poses at 74 ms a frame; the wrong results it exists for
    (a search from 5 cm off, tests/test_tracking_tracker.py) fit at 0.33-0.40 with the floor at 0.06.
    0: every bad start searches the coarse grid too."""
    coarse_iterations: int = 10
    """Iterations of that coarse-grid stage (0 = never)."""
    coarse_init_search_size: float = 0.05
    """Start search size of the coarse-grid stage per dimension."""
    coarse_scale_coefficient: float = 0.5
    """s_c of the coarse-grid stage (its fitness is in units of the coarse truncation)."""


@dataclass
class SensorConfig:
    """What the depth sensor can measure: readings beyond its range are treated as missing."""

    min_depth: float = 0.1
    """Depth readings nearer than this (metres) are dropped before tracking, fusion and mapping (0 = keep
    all): no depth sensor measures below about 0.1 m (Kinect v1 0.4 m, RealSense D435 0.1-0.3 m), so
    such readings are specks on the lens or a hand in front of it."""
    max_depth: float = 10.0
    """Depth readings beyond this (metres) are dropped before tracking, fusion and mapping (0 = keep all).
    Structured-light and stereo noise grows with the square of the depth, and outliers at tens of metres
    (a RealSense D435 reads 10-41 m in a tenth of some frames' pixels) only allocate blocks far away."""
    depth_sigma: tuple[float, float, float] = (0.0012, 0.0019, 0.4)
    """Depth noise model (a, b, z0): sigma(z) = a + b (z - z0)^2 metres (default: Kinect v1, Nguyen et al.)."""


@dataclass
class MovingVolumeConfig:
    """The dense window of fine voxels that follows the camera (Algorithm 1)."""

    size: tuple[float, float, float] = (8.0, 8.0, 6.0)
    """Window extent in metres along x, y, z (14 x 14 x 6 for buildings)."""
    voxel_size: float = 0.01
    """Voxel edge in metres (0.02 for buildings)."""
    trunc_voxels: float = 3.0
    """Truncation distance in voxels."""
    max_weight: float = 40.0
    """Cap on the accumulated integration weight per voxel."""
    recentre_distance: float = 1.0
    """Recentre an axis when the camera is farther than this (metres) from the anchor along it (tau_v)."""


@dataclass
class CoarseGridConfig:
    """The global explicit TSDF + RGB grid at coarse resolution."""

    voxel_size: float = 0.1
    """Voxel edge in metres (about 200 voxels along the scene: 10-25 cm)."""
    trunc: float = 0.2
    """Truncation distance c_trunc in metres."""
    max_weight: float = math.inf
    """Cap on the accumulated weight per voxel (.inf keeps re-integrating corrected frames exact)."""
    keyframe_depth_downsample: int = 4
    """Keyframe depth is kept at 1/this resolution so frames can be de- and re-integrated after BA."""


@dataclass
class ResidualConfig:
    """The implicit residual: hash grid + OneBlob encodings and two tiny MLPs."""

    enabled: bool = True
    """Learn TSDF and colour residuals over the coarse grid (off = the explicit result only)."""
    trunc: float = 0.05
    """Truncation distance tr of the residual field in metres."""
    hash_levels: int = 16
    """Resolution levels of the hash encoding."""
    hash_features: int = 2
    """Features per level."""
    hash_base_resolution: int = 16
    """Coarsest grid resolution (cells along the scene bound)."""
    hash_finest_cell: float = 0.02
    """Cell size of the finest level in metres."""
    hash_log2_table_size: int = 16
    """log2 of entries per level table (16 for rooms up to 21 for buildings)."""
    oneblob_bins: int = 16
    """Bins of the OneBlob positional encoding per coordinate."""
    sdf_hidden: int = 32
    """Hidden width of the SDF decoder."""
    geo_features: int = 15
    """Geometry features passed from the SDF decoder to the colour decoder."""
    color_hidden: int = 32
    """Hidden width of the colour decoder."""
    hash_kernel: Literal["taichi", "torch"] = "taichi"
    """The hash-grid lookup: Taichi kernels (2-3x faster on the CPU) or the PyTorch reference."""
    partial_coarse: bool = True
    """Where some of a point's 8 coarse voxels are unobserved, read the coarse base from the observed
    ones (the trilinear weights renormalised) instead of as free space: the residual then starts from a
    surface across the coarse grid's border cells and holes smaller than about two voxels."""


@dataclass
class MappingConfig:
    """Online training of the residual from the keyframe database."""

    keyframe_every: int = 5
    """Every K-th frame (by index) becomes a keyframe when it is fused
    (:class:`~taichi_remix.pose_store.PoseStore`)."""
    keyframe_pixel_fraction: float = 0.2
    """Fraction of a keyframe's valid-depth pixels kept in the database (see
    :class:`~taichi_remix.mapping.keyframes.KeyframeDatabase` for why a fifth)."""
    attach_frames: bool = True
    """Attach each fused frame that is not a keyframe to the latest keyframe: the database keeps the same
    share of the pixels it adds (those the keyframe did not see within ``residual.trunc``), and they move
    with the keyframe under bundle adjustment (off: frames between keyframes reach the field only as one
    mapping step's current-frame rays)."""
    map_every: int = 5
    """Run mapping (and BA) every this many frames (100 in lite)."""
    iterations: int = 5
    """Mapping iterations N_m per mapping call (3 in lite)."""
    warmup_iterations: int = 200
    """Mapping iterations on the first frame."""
    final_iterations: int = 100
    """Mapping iterations over every keyframe after the last frame, before the mesh (all threads); each
    background step stands in for one of them, down to ``final_min_iterations``."""
    final_min_iterations: int = 25
    """The fewest final-pass steps, however many background steps ran."""
    background_steps: bool = True
    """Let the mapping process (``system.worker: process``) run mapping steps over the keyframes whenever it
    has no frame to take in, at idle CPU priority (on the frontend's spare cycles only; Linux)."""
    rays_per_step: int = 2048
    """Rays sampled from the keyframe database per iteration."""
    current_frame_rays: int = 256
    """Extra rays from the newest frame per iteration."""
    surface_samples: int = 48
    """Samples per ray within +-range_d of the observed depth (21 in lite)."""
    uniform_samples: int = 11
    """Stratified samples per ray in [near, far]."""
    range_d: float = 0.15
    """Half-width in metres of the near-surface sampling band (0.5 for buildings)."""
    near: float = 0.1
    """Near bound of the uniform samples in metres."""
    far: float = 6.0
    """Far bound of the uniform samples in metres."""
    lr: float = 0.01
    """Adam learning rate of the hash grid and decoders."""
    betas: tuple[float, float] = (0.9, 0.99)
    """Adam betas."""
    w_rgb: float = 5.0
    """Weight of the RGB rendering loss."""
    w_depth: float = 0.1
    """Weight of the depth rendering loss."""
    w_sdf: float = 1000.0
    """Weight of the approximate TSDF loss inside the truncation band. Its error is in metres^2, so per
    truncation unit squared it weighs ``w_sdf * residual.trunc**2``: 2.5 at 5 cm, a quarter of ``w_fs``,
    which keeps silhouettes sharp on exact depth. The Kinect configs (``tum``, ``synthetic``) set 4000,
    the two terms level (Co-SLAM's balance at its truncations): where the noise exceeds the truncation
    (Kinect v1 at 4-6 m) the deeper readings of a surface no longer erase it (see ``tum.yaml``)."""
    w_fs: float = 10.0
    """Weight of the free-space loss in front of the band (in truncation units)."""
    w_smooth: float = 1e-6
    """Weight of the hash-feature smoothness loss (1e-6 rooms to 1e-3 buildings)."""


@dataclass
class BAConfig:
    """Residual bundle adjustment of the keyframe poses."""

    mode: Literal["none", "tba", "rba"] = "rba"
    """none, traditional per-keyframe BA (tba) or the residual pose MLP (rba)."""
    iterations: int = 5
    """BA iterations N_b per mapping call."""
    lr: float = 5e-4
    """Adam learning rate of the pose MLP."""
    tba_lr: float = 1e-3
    """Adam learning rate of the free per-keyframe corrections (tba; radians and metres)."""
    hidden: int = 256
    """Hidden width of the pose MLP."""
    layers: int = 3
    """Hidden layers of the pose MLP."""
    pose_scale: float = 0.01
    """Scale of the MLP's 6-D output (0.01 rooms, 1.0 buildings)."""
    amplification: float = 1.0
    """Gradient amplification k: the coarse TSDF is clamped to [-k, k] during BA (1 = off, 2 buildings)."""
    index_horizon: int = 4
    """Keyframe count the MLP's index input is first normalised by (doubles when exceeded; see ba.py)."""
    reintegrate: bool = True
    """Move the keyframes BA moved in the coarse grid too: remove each at its old pose and integrate it at
    the corrected one."""


@dataclass
class SystemConfig:
    """How the run uses the machine."""

    seed: int = 0
    """Seed of every random generator (templates, ray sampling, network initialisation)."""
    deterministic: bool = False
    """Run mapping in the tracking thread with fixed seeds (reproducible, slower)."""
    mapping_threads: int = 0
    """Torch threads of mapping and BA (0: 1 beside tracking, the backend's count when deterministic)."""
    worker: Literal["process", "thread"] = "process"
    """Where mapping runs beside the frontend (unless deterministic): a child process (it maps while the
    frontend tracks) or a thread (sharing the GIL and the Taichi runtime with the frontend, which waits
    for the warm-up; see :mod:`taichi_remix.mapping_process`)."""
    max_lead_frames: int = 120
    """The tracker never runs more than this many frames ahead of the mapper (the frames in between wait in
    memory: about 250 MB at 640x480). With the mapping process a lead of 120 frames let the frontend track
    through lite's warm-up on the 300-frame 640x480 room (4.33 against 3.86 frames/s with 30)."""
    checkpoint_every: int = 50
    """Write a resumable checkpoint every this many keyframes."""
    checkpoint_seconds: float = 120.0
    """Also write one once this many seconds passed since the last (0 = only by keyframes): a killed run
    loses at most about this much work."""
    max_unreadable_frames: int = 10
    """Frames in a row whose images cannot be read that are skipped (each as a frame without depth, with
    a warning) before the run stops (with a checkpoint); 0 stops at the first."""


@dataclass
class Config:
    """The whole resolved configuration of a run."""

    sensor: SensorConfig = field(default_factory=SensorConfig)
    """The depth sensor's range."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Camera tracking."""
    moving_volume: MovingVolumeConfig = field(default_factory=MovingVolumeConfig)
    """The moving fine TSDF volume."""
    coarse: CoarseGridConfig = field(default_factory=CoarseGridConfig)
    """The global coarse grid."""
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    """The residual network."""
    mapping: MappingConfig = field(default_factory=MappingConfig)
    """Online mapping."""
    ba: BAConfig = field(default_factory=BAConfig)
    """Bundle adjustment."""
    system: SystemConfig = field(default_factory=SystemConfig)
    """Threads, seeds, checkpoints."""


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass: {field name: the string literal under it}."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = nxt.value.value
    return docs
