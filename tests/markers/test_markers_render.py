"""The marker-scene renderer: determinism, visibility, occlusion, exact marker placement."""

from __future__ import annotations

import numpy as np

from poseflex_classic.markers.detect import detect_markers, make_detector, select_markers
from poseflex_classic.markers.render import MarkerRenderer
from poseflex_classic.markers.robot import MarkerSpec


def test_same_seed_same_bytes(renderer22, q_home):
    a = renderer22.render(q_home, rng=7)
    b = renderer22.render(q_home, rng=7)
    c = renderer22.render(q_home, rng=8)
    assert a.dtype == np.uint8 and a.shape == (960, 1280)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_edges_land_where_the_model_puts_them(robot22, q_home, true_corners):
    """Without blur and noise, a marker's black square covers exactly its projected area."""
    r = MarkerRenderer(robot22, supersample=8)
    img = r.render(q_home, rng=0, noise_sigma=0.0, blur_sigma=0.0).astype(float)
    uv = true_corners(robot22, q_home, robot22.T_cam_base, 6)  # a base marker, near-frontal
    # sample the left edge's midpoint row: the pixel straddling the edge is the area-weighted mix
    mid = (uv[0] + uv[3]) / 2
    v, u_edge = round(mid[1]), mid[0]
    u = int(np.floor(u_edge + 0.5))
    white, black = img[v, u - 3], img[v, u + 3]
    frac_black = (u + 0.5) - u_edge
    expected = white + (black - white) * frac_black
    assert abs(img[v, u] - expected) < 0.12 * (white - black)


def test_back_facing_and_occluded_markers_are_hidden(robot22, q_home):
    # marker 20 on the base's back face (faces away), 21 inside the base box (behind its front
    # face), 22 on the front face like the visible control marker 6
    def spec(i, R, p):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return MarkerSpec(i, 0, 22.0, T)

    front = robot22.marker(6).T_link_marker[:3, :3]
    back = np.column_stack([[-1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    extra = (
        spec(20, back, (0.0, 40.5, -22.5)),
        spec(21, front, (0.0, -10.0, -22.5)),
    )
    robot = robot22.replace(markers=robot22.markers + extra)
    img = MarkerRenderer(robot).render(q_home, rng=1)
    det = select_markers(detect_markers(img, make_detector("DICT_4X4_50")), robot.marker_ids)
    ids = set(det.ids.tolist())
    assert {6, 7} <= ids
    assert 20 not in ids and 21 not in ids


def test_rendered_corners_detect_within_noise(robot22, renderer22, q_home, true_corners):
    """22 mm markers, sigma 2 grey levels, 0.6 px blur: OpenCV's subpix corners are within 0.8 px;
    the edge refinement brings the median under 0.2 px."""
    from poseflex_classic.markers.detect import refine_corners_edges

    img = renderer22.render(q_home, rng=3)
    det = select_markers(detect_markers(img, make_detector("DICT_4X4_50")), robot22.marker_ids)
    assert len(det) >= 5
    refined = refine_corners_edges(
        img, refine_corners_edges(img, det.corners, robot22.camera), robot22.camera
    )
    e0, e1 = [], []
    for i, c0, c1 in zip(det.ids, det.corners, refined, strict=True):
        uv = true_corners(robot22, q_home, robot22.T_cam_base, int(i))
        e0.append(np.linalg.norm(c0 - uv, axis=1))
        e1.append(np.linalg.norm(c1 - uv, axis=1))
    e0, e1 = np.concatenate(e0), np.concatenate(e1)
    assert e0.max() < 0.8
    assert np.median(e1) < 0.2 and np.median(e1) < np.median(e0)


def test_markers_can_be_hidden(robot22, renderer22, q_home):
    """``markers=False`` renders the bare arm: no marker is found, the arm itself is unchanged."""
    det = make_detector(robot22.dictionary)
    shown = renderer22.render(q_home, rng=3)
    bare = renderer22.render(q_home, rng=3, markers=False)
    assert len(select_markers(detect_markers(shown, det), robot22.marker_ids)) >= 4
    assert len(select_markers(detect_markers(bare, det), robot22.marker_ids)) == 0
    differs = np.abs(shown.astype(int) - bare) > 20
    assert 0 < differs.mean() < 0.02  # only the small plates change
