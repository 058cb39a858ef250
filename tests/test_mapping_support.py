"""The keyframe support test that trims the mixed mesh, and the depth ranges it reads."""

import numpy as np

from scenes import plane_depth
from taichi_remix.geometry import Intrinsics
from taichi_remix.mapping.support import GRAZING_VIEWS, View, supported, view_counts, with_ring
from taichi_remix.volume.coarse import cell_camera, depth_range, subsample

INTR = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)
WALL = 2.0


def wall_view(hole: bool = False):
    """A camera at the origin looking down +z at the wall z = 2 (depth blanked in the middle third)."""
    pose = np.eye(4)
    depth = plane_depth(INTR, pose, [0, 0, 1], WALL)
    if hole:
        depth[20:40, 27:53] = 0
    return View(np.stack([depth, depth, depth], -1), INTR, pose)


def test_points_on_the_wall_are_supported_those_in_free_space_or_behind_it_are_not():
    x, y = np.meshgrid(np.linspace(-0.4, 0.4, 9), np.linspace(-0.3, 0.3, 7))
    on = np.stack([x.ravel(), y.ravel(), np.full(x.size, WALL)], 1)
    views = [wall_view()]
    assert supported(on - [0, 0, 0.04], views, 0.05).all()  # inside the margin in front
    assert supported(on + [0, 0, 0.02], views, 0.05).all()  # inside half the margin behind
    assert not supported(on + [0, 0, 0.04], views, 0.05).any()  # a shell behind the visible surface
    assert not supported(on - [0, 0, 0.2], views, 0.05).any()  # the rays passed through
    assert not supported(on + [0, 0, 0.2], views, 0.05).any()  # never seen: behind the wall
    assert not supported(np.array([[5.0, 0.0, 2.0]]), views, 0.05).any()  # outside every view


def test_a_hole_in_the_depth_is_supported_unless_another_view_sees_through_it():
    centre = np.array([[0.0, 0.0, WALL]])
    assert supported(centre, [wall_view(hole=True)], 0.05).all()
    in_front = centre - [0, 0, 0.5]
    assert not supported(in_front, [wall_view(hole=True), wall_view()], 0.05).any()


def test_a_majority_of_views_decides_a_point_some_see_in_front_of_their_depth():
    point = np.array([[0.0, 0.0, WALL]])
    near = wall_view()
    far = near._replace(depth=near.depth + 1.0)  # as if the wall were 1 m farther: the point is in free space
    assert supported(point, [near, near, far], 0.05).all()
    assert not supported(point, [near, far, far], 0.05).any()
    counts = view_counts(point, [near, far, far], 0.05)
    assert counts["near"][0] == 1 and counts["free"][0] == 2


def test_a_structure_thinner_than_the_reduction_is_supported_through_the_depth_range():
    wall = wall_view()
    pole = wall.depth.copy()
    pole[..., 0] = WALL + 1.0  # the centre pixels missed the pole in front of a farther wall
    pole[..., 1] = WALL  # some full-resolution pixels hit it
    pole[..., 2] = WALL + 1.0
    point = np.array([[0.0, 0.0, WALL]])
    assert supported(point, [wall._replace(depth=pole)] * 3, 0.05).all()
    in_between = point + [0, 0, 0.5]  # between the pole and the wall: neither surface
    assert not supported(in_between, [wall._replace(depth=pole)], 0.05).any()


def test_a_surface_seen_edge_on_is_supported_where_enough_keyframes_span_it_and_none_sees_through():
    wall = wall_view()
    board = wall.depth.copy()
    board[..., 0] = WALL + 1.0  # the centre pixels graze the board's top and end on a farther wall
    board[..., 1] = WALL - 0.5  # its front edge
    board[..., 2] = WALL + 1.0
    point = np.array([[0.0, 0.0, WALL]])  # on the top, half a metre behind the edge: no end of any range
    edge_on = wall._replace(depth=board)
    counts = view_counts(point, [edge_on] * 3, 0.05)
    assert counts["spanned"][0] == 3 and counts["near"][0] == counts["near_range"][0] == 0
    assert supported(point, [edge_on] * GRAZING_VIEWS, 0.05).all()
    assert not supported(point, [edge_on] * (GRAZING_VIEWS - 1), 0.05).any()
    past = wall._replace(depth=wall.depth + 1.0)  # a keyframe that saw the wall behind: the point is free
    assert not supported(point, [edge_on] * GRAZING_VIEWS + [past], 0.05).any()


def test_a_point_reads_the_reduced_cell_that_holds_its_nearest_full_resolution_pixel():
    pose = np.eye(4)
    depth = plane_depth(INTR, pose, [0, 0, 1], WALL)
    depth[:, 12] = 1.5  # a pole in the first column of the fourth 4 x 4 cell
    reduced, _, sub = subsample(depth, np.zeros(depth.shape + (3,), np.uint8), INTR, 4)
    cells = np.concatenate([reduced[..., None], depth_range(depth, 4, reduced.shape)], -1)
    view = View(cells, cell_camera(sub, 4), pose, 4)
    assert view.intrinsics == INTR
    pole = np.array([[(12 - INTR.cx) / INTR.fx * 1.5, 0.0, 1.5]])  # on pixel column 12: cell 3, not 2
    assert view_counts(pole, [view], 0.05)["near_range"][0] == 1
    assert supported(pole, [view], 0.05).all()
    top = np.array([[0.0, (-0.4 - INTR.cy) / INTR.fy * WALL, WALL]])  # nearest pixel: row 0, 0.4 px above it
    assert view_counts(top, [view], 0.05)["near"][0] == 1


def test_depth_range_keeps_a_structure_thinner_than_the_reduction():
    depth = np.full((8, 12), 3.0, np.float32)
    depth[:, 5] = 1.0  # a pole one pixel wide, between the centre pixels the reduction keeps
    depth[0:4, 8:12] = 0.0  # a cell without depth
    reduced, _, _ = subsample(depth, np.zeros((8, 12, 3), np.uint8), INTR, 4)
    assert np.all(reduced[reduced > 0] == 3.0) and reduced[0, 2] == 0.0  # the pole is gone from the reduction
    r = depth_range(depth, 4, reduced.shape).astype(np.float32)
    assert r.shape == (2, 3, 2)
    np.testing.assert_allclose(r[:, 1], [[1.0, 3.0], [1.0, 3.0]])
    np.testing.assert_allclose(r[:, 0], [[3.0, 3.0], [3.0, 3.0]])
    np.testing.assert_allclose(r[0, 2], [0.0, 0.0])
    np.testing.assert_allclose(r[1, 2], [3.0, 3.0])


def test_each_ring_adds_the_faces_sharing_a_vertex_with_a_kept_face_and_no_others():
    # a strip of 6 triangles over vertices 0..7: face k = (k, k + 1, k + 2)
    faces = np.array([[k, k + 1, k + 2] for k in range(6)])
    keep = np.zeros(6, bool)
    keep[0] = True  # vertices 0, 1, 2: faces 1 and 2 share a vertex with it, face 3 does not
    assert with_ring(faces, keep).tolist() == [True, True, True, False, False, False]
    assert with_ring(faces, keep, rings=2).tolist() == [True, True, True, True, True, False]  # vertices 0..4
    assert not with_ring(faces, np.zeros(6, bool)).any()
    assert with_ring(np.zeros((0, 3), np.int64), np.zeros(0, bool)).shape == (0,)
