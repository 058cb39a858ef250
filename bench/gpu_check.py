"""The CUDA check (issue 18) as one prepared run that fits a short device window: the device, the CUDA
tests, ``fuse`` with the lite and full presets on a synthetic 640x480 Kinect room, and one table.

Steps, each under its own time limit so that the whole stays inside ``--budget`` seconds:
1. ``taichi-remix backend`` on the arch (device, memory, torch's device);
2. ``taichi-remix synth`` of the room (``--frames``, 640x480, Kinect noise);
3. ``pytest`` of the volume, tracking, mapping and device tests with ``TAICHI_REMIX_TEST_ARCH`` = the arch;
4. ``taichi-remix fuse --preset lite`` and ``--preset full`` (mapping and BA on, evaluated), while the
   GPU's used memory is sampled (``nvidia-smi``, every process on the card: the frontend, the mapping
   process and Taichi's pool);
5. the table: frames/s against the paper's RTX 3090 Ti figures (25 lite, 12 full), ATE, the mesh's F1,
   peak RSS and GPU memory (paper: 8.0 and 9.8 GB): as sampled here, and as the run's ``metrics.json``
   records it (after each mapping step, ``run.peak_gpu_mib``); written to ``OUT/gpu_check.txt`` too.

Open3D, the peer of ``bench/track.py`` and ``bench/online.py``, is not on the GPU machine and its wheel
does not fit what travels there, so this check has no peer row; run those benches on a machine with it.

On the GPU machine (Python 3.12, CUDA torch, NumPy, scikit-image, OpenCV, click; no Taichi or trimesh),
with the two wheels it lacks fetched here into ``.whl`` (ignored by git; the device tool's README gives the
``pip download`` line: taichi 1.7.4 cp312, about 56 MB, and trimesh) and carried, one command installs them
and the package (offline) and runs the check::

    PYTHONUNBUFFERED=1 python3 bench/gpu_check.py --wheels .whl --out $OUT

Here first, on the CPU: ``python bench/gpu_check.py --arch cpu --frames 20 --no-tests``.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

PAPER_FPS = {"lite": 25.0, "full": 12.0}
"""RemixFusion's frames/s on an RTX 3090 Ti (the paper's table of run times)."""
PAPER_GPU_GB = {"lite": 8.0, "full": 9.8}
TESTS = ["tests/test_volume_*.py", "tests/test_tracking_*.py", "tests/test_mapping_*.py", "tests/test_device.py"]


class GpuMemory:
    """The GPU's used memory (MiB, every process) sampled every ``period`` seconds while in the block; None
    where ``nvidia-smi`` is missing."""

    def __init__(self, period: float = 0.5):
        self.period = period
        self.peak: float | None = None
        self._stop = threading.Event()
        self._tool = shutil.which("nvidia-smi")

    def _sample(self) -> None:
        while not self._stop.is_set():
            out = subprocess.run([self._tool, "--query-gpu=memory.used", "--format=csv,noheader,nounits"],
                                 capture_output=True, text=True)
            if out.returncode == 0 and out.stdout.strip():
                used = float(out.stdout.split()[0])
                self.peak = used if self.peak is None else max(self.peak, used)
            self._stop.wait(self.period)

    def __enter__(self) -> "GpuMemory":
        if self._tool:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._tool:
            self._thread.join()


def run(cmd: list[str], limit: float, env: dict | None = None) -> tuple[int, float, str]:
    """(exit status, seconds, the last lines of its output) of ``cmd``; 124 when it ran past ``limit``."""
    t0 = time.perf_counter()
    print("$", " ".join(cmd), flush=True)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=max(limit, 1.0), env=env)
        code, out = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as e:
        code, out = 124, (e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace")
    tail = "\n".join(out.strip().splitlines()[-3:])
    print(tail, flush=True)
    return code, time.perf_counter() - t0, tail


def install(wheels: Path, site: Path = Path("/tmp/site")) -> None:
    """Install ``wheels`` into ``site`` (put first on the path of every step) and this checkout, editable,
    without the network or a build environment."""
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-cache-dir"]
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")]))
    found = sorted(wheels.glob("*.whl"))
    steps = [pip + ["--no-compile", "--upgrade", "--target", str(site), *map(str, found)]] if found else []
    for cmd in steps + [pip + ["--no-build-isolation", "-e", str(Path(__file__).resolve().parents[1])]]:
        code, _, tail = run(cmd, 180)
        if code != 0:
            raise SystemExit(f"gpu_check: install failed ({code}): {tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", default="cuda", choices=["cuda", "cpu"], help="Taichi arch (default cuda)")
    parser.add_argument("--frames", type=int, default=300, help="frames of the synthetic room (default 300)")
    parser.add_argument("--presets", nargs="+", default=["lite", "full"], choices=["lite", "full"])
    parser.add_argument("--no-tests", action="store_true", help="skip the CUDA tests")
    parser.add_argument("--budget", type=float, default=540.0, help="seconds for the whole check (default 540)")
    parser.add_argument("--out", default=os.environ.get("OUT", "gpu-check"), help="folder of the runs and table")
    parser.add_argument("--wheels", help="install these wheels (into /tmp/site) and this package first (offline)")
    args = parser.parse_args()
    start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.wheels:
        install(Path(args.wheels))
    exe = [sys.executable, "-m", "taichi_remix", "--arch", args.arch]

    def left() -> float:
        return args.budget - (time.perf_counter() - start)

    lines = []
    code, _, device = run(exe + ["backend"], 120)
    lines.append(device if code == 0 else f"backend failed ({code}): {device}")
    seq = out / "room"
    code, synth_s, tail = run(exe + ["synth", str(seq), "--scene", "room", "--frames", str(args.frames),
                                     "--width", "640", "--height", "480", "--noise", "kinect"], min(180, left()))
    if code != 0:
        raise SystemExit(f"gpu_check: synth failed ({code}): {tail}")
    if not args.no_tests:
        env = {**os.environ, "TAICHI_REMIX_TEST_ARCH": args.arch}
        tests = [str(p) for pattern in TESTS for p in sorted(Path().glob(pattern))]
        code, tests_s, tail = run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests],
                                  min(240, left() - 60 * len(args.presets)), env)
        lines.append(f"tests ({args.arch}): {tail.splitlines()[-1] if tail else ''} [{tests_s:.0f} s, exit {code}]")
    rows = []
    for preset in args.presets:
        folder = out / preset
        with GpuMemory() as gpu:
            code, wall, tail = run(exe + ["fuse", str(seq), "--preset", preset, "--out", str(folder), "--force"],
                                   left() - 5)
        metrics = folder / "metrics.json"
        if code != 0 or not metrics.is_file():
            rows.append(f"{preset:6s} failed ({code}): {tail.splitlines()[-1] if tail else ''}")
            continue
        m = json.loads(metrics.read_text())
        fps = m["run"]["total_fps"]
        ate = 100 * m["trajectory"]["traj.txt"]["ate"]["rmse_m"]
        f1 = m["mesh"]["mesh.ply"]["f1"]
        gpu_gb = f"{gpu.peak / 1024:6.1f}" if gpu.peak is not None else "   n/a"
        run_gpu = m["run"].get("peak_gpu_mib")
        run_gb = f"{run_gpu / 1024:7.1f}" if run_gpu is not None else "    n/a"
        rows.append(f"{preset:6s} {fps:8.2f} {fps / PAPER_FPS[preset]:8.2f} {ate:7.2f} {f1:6.3f} "
                    f"{m['run']['peak_rss_mib']:8.0f} {gpu_gb} {run_gb} {PAPER_GPU_GB[preset]:8.1f} "
                    f"{wall:7.0f}")
    table = [f"gpu_check: {args.frames} frames of a 640x480 Kinect-noise room, arch {args.arch}, "
             f"{time.perf_counter() - start:.0f} s in all (synth {synth_s:.0f} s)", *lines,
             "preset  frames/s  x paper  ATE cm     F1  RSS MiB  GPU GB  run's GB  paper GB  wall s", *rows]
    text = "\n".join(table)
    (out / "gpu_check.txt").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
