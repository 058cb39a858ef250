"""``taichi-remix fuse --residual on``: the mixed map, its mesh and checkpoint, at gt and tracked poses."""

import pytest
import trimesh
from click.testing import CliRunner
from mesh_files import check_mesh_file
from small_runs import SMALL_MAPPING, SMALL_SEARCH
from taichi_remix.cli.main import cli

from taichi_remix.synth import generate


@pytest.mark.parametrize("poses", ["gt", pytest.param("tracked", marks=pytest.mark.slow)])
def test_residual_run_writes_the_mixed_mesh_and_a_checkpoint(tmp_path, taichi_backend, poses):
    seq = generate(tmp_path / "seq", frames=10, width=160, height=120)
    run = tmp_path / "run"
    result = CliRunner().invoke(cli, ["--arch", "cpu", "fuse", str(seq), "--poses", poses, "--residual", "on",
                                      "--preset", "full", "--out", str(run), *SMALL_MAPPING, *SMALL_SEARCH],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    # the full preset's schedule: warm-up on frame 0, then 2 mapping and 5 BA steps at frame 5 (frames 0-9, map_every 5), 3 at the end
    assert "mapping: 8 steps" in result.stdout and "then 3 final steps" in result.stdout
    assert "BA (rba): 5 steps" in result.stdout
    for name in ("mesh.ply", "mesh_coarse.ply", "traj.txt", "traj_frontend.txt", "config.yaml", "timings.csv",
                 "mapping.csv"):
        assert (run / name).is_file(), name
    kinds = [row.split(",")[1] for row in (run / "mapping.csv").read_text().splitlines()[1:]]
    # the mapping process's background steps (as many as its idle time allowed) come before the final pass
    assert [k for k in kinds if k != "background"] == ["map"] * 8 + ["ba"] * 5 + ["final"] * 3
    assert "background" not in kinds[kinds.index("final"):]
    mesh = trimesh.load(run / "mesh.ply", process=False)
    assert len(mesh.faces) > 1000
    for name in ("mesh.ply", "mesh_coarse.ply"):
        check_mesh_file(run / name)
    assert not [p for p in run.rglob("*") if p.name.startswith(".")]  # no temporary left
