"""How far a sequence's ground truth agrees with estimators that do not depend on each other: a check of
the reference before an ATE difference of a few millimetres is read as a tracker's error.

For every consecutive frame pair it prints the relative motion (translation in cm and rotation vector in
degrees, in the earlier frame's camera) of the ground truth, of taichi-remix's tracker (the default
config of the sequence, explicit pipeline), of Open3D's frame-to-model odometry (bench/track.py's peer,
at its default truncation) and of Open3D's frame-to-frame RGB-D odometry (hybrid depth and colour term,
and colour term alone, at three depth cut-offs). Then, per estimator, how far its motion lies from the
ground truth's and from the median of the Open3D frame-to-frame estimates (the consensus): an estimator
close to the consensus and far from the ground truth says the reference, not the tracker, is off.

    python bench/gt_check.py --seq ../shared/data/3dmatch_seq01_nvblox --frames 3
"""

import argparse
import sys
from types import SimpleNamespace

import numpy as np
from common import require_open3d

CUTOFFS = (3.0, 4.0, 6.0)
"""Depth cut-offs (metres) of the frame-to-frame odometry runs."""


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose of camera ``b`` in camera ``a``'s frame."""
    return np.linalg.inv(a) @ b


def motion(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation cm, rotation vector degrees) of a relative pose."""
    from taichi_remix.geometry import so3_log

    return 100.0 * T[:3, 3], np.degrees(so3_log(T[:3, :3]))


def difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(cm, degrees) between two relative poses."""
    t, r = motion(relative(a, b))
    return float(np.linalg.norm(t)), float(np.linalg.norm(r))


def ours(seq, cfg) -> np.ndarray:
    """taichi-remix's tracked poses (explicit pipeline, the first frame placed at its ground truth)."""
    from taichi_remix.slam import Reconstruction

    rec = Reconstruction(cfg, residual=False)
    for frame in seq:
        rec.process(frame)
    return rec.frontend_poses


def frame_to_frame(seq) -> dict[str, list[np.ndarray]]:
    """Open3D's RGB-D odometry between consecutive frames, per term and depth cut-off: relative poses."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    intr = seq.intrinsics
    pinhole = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    terms = {"hybrid": o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(),
             "colour": o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm()}
    out: dict[str, list[np.ndarray]] = {}
    for cutoff in CUTOFFS:
        images = []
        for f in seq:
            depth = o3d.geometry.Image(np.where(f.depth <= cutoff, f.depth, 0).astype(np.float32))
            color = o3d.geometry.Image(np.ascontiguousarray(f.rgb))
            images.append(o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, depth, 1.0, cutoff, convert_rgb_to_intensity=True))
        for name, term in terms.items():
            option = o3d.pipelines.odometry.OdometryOption()
            option.depth_max = cutoff
            motions = []
            for i in range(1, len(images)):
                ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                    images[i], images[i - 1], pinhole, np.eye(4), term, option)
                motions.append(T if ok else np.full((4, 4), np.nan))
            out[f"o3d f2f {name} {cutoff:g} m"] = motions
    return out


def frame_to_model(seq, cfg) -> np.ndarray:
    """Open3D's frame-to-model poses as bench/track.py runs them (its default truncation)."""
    import track

    args = SimpleNamespace(threads=2, o3d_blocks=10_000, trunc_voxels=track.OPEN3D_TRUNC, mesh=None)
    return track.run_open3d(args, cfg, seq)["poses"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seq", required=True, help="RGB-D sequence with ground-truth poses")
    parser.add_argument("--frames", type=int, default=3, help="first frames to compare (default 3)")
    args = parser.parse_args()
    require_open3d()
    from taichi_remix.backend import init_backend
    from taichi_remix.config_files import dataset_config_for, default_preset, load_config
    from taichi_remix.geometry import so3_exp
    from taichi_remix.io.sequence import open_sequence

    init_backend("cpu", threads=2)
    seq = open_sequence(args.seq, max_frames=args.frames)
    n = len(seq)
    gt = [r.gt_pose for r in seq.records]
    if n < 2 or any(p is None for p in gt):
        sys.exit(f"{args.seq}: the compared frames (at least 2) all need a ground-truth pose")
    cfg = load_config(default_preset("cpu"), dataset_config_for(seq.layout, seq.path))
    tracked = {"taichi-remix": ours(seq, cfg), "o3d frame-to-model": frame_to_model(seq, cfg)}
    estimates = {name: [relative(p[i - 1], p[i]) for i in range(1, n)] for name, p in tracked.items()}
    consensus_of = frame_to_frame(seq)
    estimates.update(consensus_of)
    truth = [relative(gt[i - 1], gt[i]) for i in range(1, n)]
    for k in range(n - 1):
        print(f"frames {k} -> {k + 1}: translation cm, rotation vector deg (in frame {k}'s camera)")
        rows = [("ground truth", truth[k])] + [(name, m[k]) for name, m in estimates.items()]
        for name, T in rows:
            t, r = motion(T)
            print(f"  {name:24s} t [{t[0]:7.3f} {t[1]:7.3f} {t[2]:7.3f}]"
                  f"  r [{r[0]:6.3f} {r[1]:6.3f} {r[2]:6.3f}]")
    print("distance of each estimate from the ground truth and from the consensus (median of the Open3D "
          "frame-to-frame estimates), mean over the pairs: cm, deg")
    consensus = []
    for k in range(n - 1):
        ts = np.array([motion(m[k])[0] for m in consensus_of.values()])
        rs = np.array([motion(m[k])[1] for m in consensus_of.values()])
        T = np.eye(4)
        T[:3, :3] = so3_exp(np.radians(np.nanmedian(rs, axis=0)))
        T[:3, 3] = np.nanmedian(ts, axis=0) / 100.0
        consensus.append(T)
    for name, T in [("ground truth", truth)] + list(estimates.items()):
        to_gt = np.mean([difference(truth[k], T[k]) for k in range(n - 1)], axis=0)
        to_consensus = np.mean([difference(consensus[k], T[k]) for k in range(n - 1)], axis=0)
        print(f"  {name:24s} to ground truth {to_gt[0]:.3f} cm {to_gt[1]:.3f} deg   "
              f"to consensus {to_consensus[0]:.3f} cm {to_consensus[1]:.3f} deg")


if __name__ == "__main__":
    main()
