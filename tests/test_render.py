"""The renderer (tcsm.agent.sim.render): a z-buffer rasteriser held to a literal ray caster."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcsm.agent.sim.render import NEAR_M, Renderer, boxes_to_triangles
from tcsm.schemas.camera import Intrinsics, pixel_rays_S

INTRINSICS = Intrinsics.from_hfov(640, 480, 79.0)
SMALL = Intrinsics(fx=60.0, fy=55.0, cx=39.5, cy=29.5, width=80, height=60)


def looking(position, yaw_rad, pitch_rad=0.0) -> np.ndarray:
    """T_W_S of an OpenCV camera at `position` heading `yaw_rad` (from world x), pitched up."""
    forward = np.array(
        [
            math.cos(pitch_rad) * math.cos(yaw_rad),
            math.cos(pitch_rad) * math.sin(yaw_rad),
            math.sin(pitch_rad),
        ]
    )
    right = np.array([math.sin(yaw_rad), -math.cos(yaw_rad), 0.0])
    T_W_S = np.eye(4)
    T_W_S[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    T_W_S[:3, 3] = position
    return T_W_S


def box_caster(center, size, yaw=0.0, box_id=7) -> Renderer:
    triangles, box_of_triangle = boxes_to_triangles([center], [size], [yaw])
    return Renderer(triangles, np.full(len(box_of_triangle), box_id, dtype=np.int32))


def plane_depth(intrinsics, T_W_S, normal_W, offset):
    """Analytic z-depth of each pixel's ray on the plane normal . p = offset (inf if parallel)."""
    x_over_z, y_over_z = pixel_rays_S(intrinsics)
    rays_S = np.stack([x_over_z, y_over_z, np.ones_like(x_over_z)], axis=-1)
    rays_W = rays_S @ T_W_S[:3, :3].T
    with np.errstate(divide="ignore"):
        return (offset - normal_W @ T_W_S[:3, 3]) / (rays_W @ normal_W)


# ---------------------------------------------------------------- renderer


def test_fronto_parallel_face_renders_at_its_z_depth_not_the_ray_length():
    # Camera at the origin looking along world +x; the box's near face is the plane x = 3.
    caster = box_caster(center=(3.5, 0.0, 0.0), size=(1.0, 4.0, 3.0))
    depth_m, ids = caster.render(INTRINSICS, looking((0, 0, 0), 0.0), max_range_m=10.0)
    assert depth_m.dtype == np.float32 and ids.dtype == np.int32
    assert depth_m.shape == ids.shape == (480, 640)
    x_over_z, y_over_z = pixel_rays_S(INTRINSICS)
    # world y = -x_S, world z = -y_S: inside the face when |x_S| < 2 and |y_S| < 1.5 at depth 3
    inside = (np.abs(x_over_z) * 3 < 2 - 0.01) & (np.abs(y_over_z) * 3 < 1.5 - 0.01)
    outside = (np.abs(x_over_z) * 3 > 2 + 0.01) | (np.abs(y_over_z) * 3 > 1.5 + 0.01)
    assert inside.sum() > 100_000 and outside.sum() > 20_000
    np.testing.assert_allclose(depth_m[inside], 3.0, rtol=0, atol=1e-5)
    assert np.all(ids[inside] == 7)
    # an off-centre pixel: its ray is 23% longer than 3 m, its depth is still 3
    assert inside[360, 570] and depth_m[360, 570] == pytest.approx(3.0, abs=1e-5)
    # rays that pass beside the box hit nothing
    assert np.all(depth_m[outside] == 0.0) and np.all(ids[outside] == -1)


def test_off_centre_pixels_of_a_yawed_box_seen_from_a_rotated_pose():
    yaw = 0.4
    normal = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    center = 6.0 * normal + np.array([0.0, 0.0, 1.0])
    # a big thin box, yawed: its face towards the camera is the plane normal . p = 6 - 0.25
    caster = box_caster(center=center, size=(0.5, 30.0, 30.0), yaw=yaw, box_id=3)
    T_W_S = looking((0.3, -0.2, 0.9), yaw_rad=0.9, pitch_rad=math.radians(12.0))
    depth_m, ids = caster.render(SMALL, T_W_S, max_range_m=100.0)
    expected = plane_depth(SMALL, T_W_S, normal, 6.0 - 0.25)
    assert np.all(np.isfinite(expected)) and np.ptp(expected) > 1.0  # depth varies over the image
    np.testing.assert_allclose(depth_m, expected, rtol=2e-5)
    assert np.all(ids == 3)


def test_camera_looking_away_sees_nothing():
    caster = box_caster(center=(3.5, 0.0, 0.0), size=(1.0, 4.0, 3.0))
    depth_m, ids = caster.render(INTRINSICS, looking((0, 0, 0), math.pi), max_range_m=10.0)
    assert np.all(depth_m == 0.0) and np.all(ids == -1)


def test_max_range_applies_to_the_z_depth():
    normal = np.array([math.cos(0.5), math.sin(0.5), 0.0])
    caster = box_caster(center=5.0 * normal, size=(0.2, 40.0, 40.0), yaw=0.5)
    T_W_S = looking((0.0, 0.0, 0.0), yaw_rad=0.0)
    expected = plane_depth(SMALL, T_W_S, normal, 5.0 - 0.1)
    max_range_m = float(np.median(expected))
    depth_m, ids = caster.render(SMALL, T_W_S, max_range_m=max_range_m)
    near, far = expected < max_range_m - 1e-3, expected > max_range_m + 1e-3
    assert near.sum() > 500 and far.sum() > 500
    np.testing.assert_allclose(depth_m[near], expected[near], rtol=2e-5)
    assert np.all(ids[near] == 7)
    assert np.all(depth_m[far] == 0.0) and np.all(ids[far] == -1)
    assert depth_m.max() <= max_range_m


def test_a_box_around_the_camera_is_seen_from_inside_and_the_near_plane_cuts_a_face():
    # Inside a closed box every ray hits its inner faces: no back-face culling.
    caster = box_caster(center=(0.0, 0.0, 0.0), size=(4.0, 6.0, 3.0))
    depth_m, ids = caster.render(SMALL, looking((0, 0, 0), 0.0), max_range_m=10.0)
    np.testing.assert_allclose(depth_m[SMALL.height // 2, SMALL.width // 2], 2.0, atol=1e-5)
    assert np.all(ids == 7) and np.all(depth_m > 0)
    # A wall crossing the near plane (one end behind the camera) is drawn where it is in front.
    wall = box_caster(center=(0.0, 1.0, 0.0), size=(10.0, 0.1, 3.0), box_id=2)
    depth_m, ids = wall.render(SMALL, looking((0, 0, 0), 0.3), max_range_m=10.0)
    seen = ids == 2
    assert 0 < seen.sum() < seen.size
    np.testing.assert_allclose(
        depth_m[seen], reference_render(wall, SMALL, looking((0, 0, 0), 0.3))[0][seen], rtol=1e-5
    )


def test_the_nearest_of_two_overlapping_boxes_wins_whatever_their_order():
    triangles, box_of = boxes_to_triangles(
        [(4.0, 0.0, 0.0), (6.0, 0.0, 0.0)], [(1.0, 2.0, 2.0), (1.0, 8.0, 8.0)], [0.0, 0.0]
    )
    for order in (np.arange(len(triangles)), np.arange(len(triangles))[::-1]):
        depth_m, ids = Renderer(triangles[order], box_of[order]).render(
            SMALL, looking((0, 0, 0), 0.0)
        )
        assert ids[SMALL.height // 2, SMALL.width // 2] == 0
        assert depth_m[SMALL.height // 2, SMALL.width // 2] == pytest.approx(3.5, abs=1e-5)
        assert set(np.unique(ids)) == {0, 1}


def reference_render(renderer: Renderer, intrinsics: Intrinsics, T_W_S, max_range_m=10.0):
    """The literal definition: one ray through every pixel centre, intersected with every
    triangle (Moller-Trumbore, float64), the nearest hit kept. Also returns, per pixel, how far
    (in barycentric units) the ray passes from the nearest triangle's edge, and the gap to the
    second-nearest hit's depth (where the two could swap under rounding)."""
    x_over_z, y_over_z = pixel_rays_S(intrinsics)
    rays = (
        np.stack([x_over_z, y_over_z, np.ones_like(x_over_z)], axis=-1).reshape(-1, 3)
        @ T_W_S[:3, :3].T
    )
    origin = T_W_S[:3, 3]
    tri = renderer._triangles_W
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(rays[:, None, :], e2[None])  # (P, T, 3)
    det = np.einsum("tk,ptk->pt", e1, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / det
        s = origin - tri[:, 0]
        b1 = np.einsum("tk,ptk->pt", s, h) * inverse
        q = np.cross(s, e1)
        b2 = np.einsum("pk,tk->pt", rays, q) * inverse
        # the ray's t, which is the z-depth here
        z = np.einsum("tk,tk->t", e2, q)[None, :] * inverse
    margin = np.minimum(np.minimum(b1, b2), 1 - b1 - b2)
    hit = np.isfinite(z) & (margin >= 0) & (z >= NEAR_M) & (z <= max_range_m)
    z = np.where(hit, z, np.inf)
    order = np.argsort(z, axis=1)
    pixels = np.arange(len(rays))
    nearest, second = order[:, 0], order[:, 1] if z.shape[1] > 1 else order[:, 0]
    depth = z[pixels, nearest]
    found = np.isfinite(depth)
    ids = np.where(found, renderer.triangle_ids[nearest], -1)
    edge_margin = np.where(found, margin[pixels, nearest], np.inf)
    with np.errstate(invalid="ignore"):  # inf - inf where nothing is hit
        tie_gap = z[pixels, second] - depth
    shape = (intrinsics.height, intrinsics.width)
    return (
        np.where(found, depth, 0.0).reshape(shape),
        ids.reshape(shape),
        edge_margin.reshape(shape),
        tie_gap.reshape(shape),
    )


@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 6).flatmap(
        lambda n: st.tuples(
            st.lists(
                st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1, 2)),
                min_size=n,
                max_size=n,
            ),
            st.lists(st.tuples(*[st.floats(0.05, 3)] * 3), min_size=n, max_size=n),
            st.lists(st.floats(-3.2, 3.2), min_size=n, max_size=n),
        )
    ),
    st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(0, 1.5)),
    st.floats(-3.2, 3.2),
    st.floats(-0.6, 0.6),
    st.floats(1.0, 10.0),
)
def test_the_rasteriser_sees_what_a_ray_through_each_pixel_centre_hits(
    boxes, position, yaw, pitch, max_range_m
):
    centers, sizes, yaws = (np.array(a, dtype=np.float64) for a in boxes)
    triangles, box_of = boxes_to_triangles(centers, sizes, yaws)
    renderer = Renderer(triangles, box_of)
    T_W_S = looking(position, yaw, pitch)
    depth_m, ids = renderer.render(SMALL, T_W_S, max_range_m=max_range_m)
    expected_depth, expected_ids, edge_margin, tie_gap = reference_render(
        renderer, SMALL, T_W_S, max_range_m
    )
    # Pixel centres within rounding of a triangle's edge, or of the range, may go either way.
    clear = ((edge_margin > 1e-6) | (edge_margin == np.inf)) & (
        np.abs(expected_depth - max_range_m) > 1e-6
    )
    clear &= ~((expected_ids == -1) & (ids != -1) & (depth_m > max_range_m - 1e-5))
    np.testing.assert_array_equal(ids[clear] == -1, expected_ids[clear] == -1)
    hit = clear & (expected_ids != -1)
    np.testing.assert_allclose(depth_m[hit], expected_depth[hit], rtol=1e-5, atol=1e-6)
    # Another box may win only where two surfaces meet at the same depth.
    swapped = hit & (ids != expected_ids)
    assert np.all(tie_gap[swapped] < 1e-5 * expected_depth[swapped] + 1e-6)


def test_bad_geometry_is_refused_with_the_shapes():
    triangles, box_of_triangle = boxes_to_triangles([(0, 0, 0)], [(1, 1, 1)], [0.0])
    with pytest.raises(ValueError, match=r"triangle_ids must have shape \(12,\)"):
        Renderer(triangles, box_of_triangle[:5])
    with pytest.raises(ValueError, match=r"sizes must have shape \(1, 3\)"):
        boxes_to_triangles([(0, 0, 0)], [(1, 1)], [0.0])


# ---------------------------------------------------------------- boxes

boxes = st.integers(1, 5).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(*[st.floats(-20, 20)] * 3), min_size=n, max_size=n),
        st.lists(st.tuples(*[st.floats(0.05, 5)] * 3), min_size=n, max_size=n),
        st.lists(st.floats(-7, 7), min_size=n, max_size=n),
    )
)


@settings(max_examples=50, deadline=None)
@given(boxes)
def test_boxes_are_closed_outward_wound_and_yawed(box_args):
    centers, sizes, yaws = (np.array(a, dtype=np.float64) for a in box_args)
    triangles, box_of_triangle = boxes_to_triangles(centers, sizes, yaws)
    n = len(centers)
    assert triangles.shape == (12 * n, 3, 3) and triangles.dtype == np.float32
    assert box_of_triangle.dtype == np.int32
    np.testing.assert_array_equal(box_of_triangle, np.repeat(np.arange(n), 12))
    for i in range(n):
        tris = triangles[box_of_triangle == i].astype(np.float64)
        # undo the yaw: every vertex is a corner (+-size/2) of the axis-aligned box
        c, s = math.cos(yaws[i]), math.sin(yaws[i])
        local = tris - centers[i]
        x, y = c * local[..., 0] + s * local[..., 1], -s * local[..., 0] + c * local[..., 1]
        local = np.stack([x, y, local[..., 2]], axis=-1)
        np.testing.assert_allclose(
            np.abs(local), np.broadcast_to(sizes[i] / 2, local.shape), atol=1e-4
        )
        # closed and consistently wound: every directed edge appears once, its reverse once
        corners = [tuple(np.sign(v).astype(int)) for v in local.reshape(-1, 3)]
        corners = np.array(corners).reshape(12, 3, 3)
        directed = Counter()
        for tri in corners:
            for a, b in ((0, 1), (1, 2), (2, 0)):
                directed[(tuple(tri[a]), tuple(tri[b]))] += 1
        assert len(directed) == 36 and set(directed.values()) == {1}
        assert all((b, a) in directed for a, b in directed)
        # normals point out of the box
        normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        outward = tris.mean(axis=1) - centers[i]
        assert np.all(np.einsum("ij,ij->i", normals, outward) > 0)


def test_yaw_turns_the_box_about_z():
    triangles, _ = boxes_to_triangles([(1.0, 2.0, 3.0)], [(4.0, 1.0, 2.0)], [math.pi / 2])
    vertices = triangles.reshape(-1, 3)
    np.testing.assert_allclose(vertices.min(axis=0), [0.5, 0.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(vertices.max(axis=0), [1.5, 4.0, 4.0], atol=1e-6)
