"""Coordinate conventions: the paper's view angles and the pixel grid."""

from __future__ import annotations

import numpy as np

from ivrom.frames import VolumeGeometry, camera_frame, make_view, rotation_y


def test_alpha_zero_is_a_rotation_about_y():
    for beta in (0.0, 30.0, 145.0):
        d_v, up = camera_frame(0.0, beta)
        np.testing.assert_allclose(d_v, rotation_y(beta) @ [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(up, [0, 1, 0], atol=1e-12)


def test_paper_views_circle_the_z_axis():
    """α = −90°, β = 0°, 30°, …, 330° (Table 1's twelve views) are twelve distinct directions in
    the xy plane, 30° apart, sharing one up vector on the z axis."""
    frames = [camera_frame(-90.0, beta) for beta in range(0, 360, 30)]
    dirs = np.array([d for d, _ in frames])
    np.testing.assert_allclose(dirs[:, 2], 0.0, atol=1e-12)
    cosines = np.sum(dirs * np.roll(dirs, -1, axis=0), axis=1)
    np.testing.assert_allclose(cosines, np.cos(np.deg2rad(30.0)), atol=1e-12)
    for d, up in frames:
        np.testing.assert_allclose(abs(up[2]), 1.0, atol=1e-12)
        assert abs(np.dot(d, up)) < 1e-12


def test_pixel_grid_centres_and_projection_agree():
    view = make_view(np.array([0.3, -0.4, -1.0]), width=6, height=4, extent=3.0)
    centres = view.pixel_centres()
    rc = view.world_to_pixel(centres)
    rows, cols = np.meshgrid(np.arange(4) + 0.5, np.arange(6) + 0.5, indexing="ij")
    np.testing.assert_allclose(rc[..., 0], rows, atol=1e-12)
    np.testing.assert_allclose(rc[..., 1], cols, atol=1e-12)
    # Row 0 is the top: its centres lie furthest along up; column 0 furthest against right.
    assert (centres[0] @ view.up > centres[-1] @ view.up).all()
    assert (centres[:, 0] @ view.right < centres[:, -1] @ view.right).all()


def test_voxel_centres_round_trip():
    g = VolumeGeometry(shape_zyx=(3, 4, 5), spacing_zyx=(2.0, 1.0, 0.5))
    np.testing.assert_allclose(g.box_min, [-1.25, -2.0, -3.0])
    np.testing.assert_allclose(g.index_to_world([0, 0, 0]), [-1.0, -1.5, -2.0])
    p = np.array([[0.1, -0.7, 2.2]])
    np.testing.assert_allclose(g.index_to_world(g.world_to_index(p)), p)
