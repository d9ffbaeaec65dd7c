import numpy as np
import pytest

from aqf.sim.geometry import Footprints, point_in_polygon


def wall(x=2.0, half_thick=0.005):
    return Footprints(box_center=[[x, 0.0]], box_half=[[half_thick, 2.0]], box_yaw=[0.0], box_owner=[-1])


@pytest.mark.parametrize("length", [0.5, 5.0, 1e3, 1e6])
def test_no_tunnelling_through_a_thin_wall_at_any_speed(length):
    fp = wall()  # 1 cm thick
    t, owner = fp.sweep([0.0, 0.0], [length, 0.0], 0.2) if length > 1.0 else fp.sweep([1.5, 0], [1.5 + length, 0], 0.2)
    start = 0.0 if length > 1.0 else 1.5
    assert owner == -1
    contact_x = start + t * length
    assert contact_x == pytest.approx(2.0 - 0.005 - 0.2, abs=1e-6)


def test_corner_contact_is_exact():
    fp = Footprints(box_center=[[0.0, 0.0]], box_half=[[1.0, 1.0]], box_yaw=[0.0], box_owner=[3])
    # moving along y = 1.15 (0.15 above the top face, less than r = 0.2): first contact is the
    # rounded corner (-1, 1) of the grown box, at distance exactly r from it
    t, owner = fp.sweep([-3.0, 1.15], [3.0, 1.15], 0.2)
    x = -3.0 + 6.0 * t
    assert owner == 3
    assert np.hypot(x + 1.0, 0.15) == pytest.approx(0.2, abs=1e-9) and x < -1.0
    assert fp.sweep([-3.0, 1.25], [3.0, 1.25], 0.2) == (1.0, None)
    # head-on into a face: contact at x = -1 - r
    t, _ = fp.sweep([-3.0, 0.3], [3.0, 0.3], 0.2)
    assert -3.0 + 6.0 * t == pytest.approx(-1.2, abs=1e-9)


def test_rotated_box_and_circle_distances():
    fp = Footprints(
        box_center=[[0, 0]],
        box_half=[[1.0, 0.1]],
        box_yaw=[np.pi / 2],
        box_owner=[0],
        circle_center=[[5, 0]],
        circle_radius=[0.5],
        circle_owner=[1],
    )
    d = fp.shape_distances(np.array([[0.0, 2.0], [0.5, 0.0], [5.0, 1.0], [0.0, 0.0]]))
    assert d[0, 0] == pytest.approx(1.0) and d[1, 0] == pytest.approx(0.4)
    assert d[2, 1] == pytest.approx(0.5) and d[3, 0] == pytest.approx(-0.1)


def test_sweep_agrees_with_dense_sampling():
    rng = np.random.default_rng(0)
    fp = Footprints(
        box_center=rng.uniform(-3, 3, (8, 2)),
        box_half=rng.uniform(0.05, 0.6, (8, 2)),
        box_yaw=rng.uniform(-np.pi, np.pi, 8),
        box_owner=np.arange(8),
        circle_center=rng.uniform(-3, 3, (3, 2)),
        circle_radius=rng.uniform(0.1, 0.4, 3),
        circle_owner=np.arange(8, 11),
    )
    checked = 0
    for _ in range(200):
        p0, p1 = rng.uniform(-4, 4, 2), rng.uniform(-4, 4, 2)
        if fp.disc_collides(p0, 0.2):
            continue
        t, _ = fp.sweep(p0, p1, 0.2)
        ts = np.linspace(0, 1, 4001)
        d = fp.distance(p0[None] + ts[:, None] * (p1 - p0)[None])
        hit = np.nonzero(d < 0.2)[0]
        t_dense = ts[hit[0]] if len(hit) else 1.0
        step = 1.0 / 4000
        assert t_dense - step - 1e-9 <= t <= t_dense + 1e-9
        checked += 1
    assert checked > 50


def test_point_in_polygon():
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2]])
    assert point_in_polygon(np.array([[1, 1], [3, 1], [-0.1, 0.5]]), sq).tolist() == [True, False, False]
