"""RRT* joint paths (OMPL) and the NLP seed (magman_drake.planning.rrt)."""

import logging

import numpy as np
import pytest

from magman_drake.planning.geometry import obstacle_circles
from magman_drake.model.platform import Platform
from magman_drake.planning.clearance import Clearance
from magman_drake.planning.rrt import RrtError, make_clearance, rrt_star_path, rrt_star_search, seed_from_path
from magman_drake.scenario import Circle, Rectangle

MARGIN = 0.005


@pytest.fixture(scope="module")
def platform():
    return Platform()


@pytest.fixture(scope="module")
def three_obstacles():
    obs = [Circle(np.array([0.06, 0.09]), 0.02), Circle(np.array([0.11, 0.05]), 0.015),
           Rectangle(np.array([0.09, 0.10]), np.array([0.14, 0.12]))]
    circles, owners = obstacle_circles(obs, return_owners=True)
    return circles, [f"obstacles[{k}]" for k in owners]


def dense_check(path, circles, platform, margin, per_segment=400):
    """Independent dense check of a joint polyline: (min plate margin, min obstacle slack, min pair slack)."""
    s = np.linspace(0.0, 1.0, per_segment)[:, None, None]
    pts = np.concatenate([path[k] + s * (path[k + 1] - path[k]) for k in range(len(path) - 1)])
    rb = platform.ball_radius
    plate = np.min(np.minimum(pts - platform.plate_min, platform.plate_max - pts))
    obs = min((np.min(np.linalg.norm(pts - c.center, axis=-1) - c.radius - rb - margin) for c in circles),
              default=np.inf)
    m = path.shape[1]
    pair = min((np.min(np.linalg.norm(pts[:, i] - pts[:, j], axis=-1) - 2 * rb - margin)
                for i in range(m) for j in range(i + 1, m)), default=np.inf)
    return plate, obs, pair


def test_one_ball_around_obstacles_is_valid_and_exact(platform, three_obstacles, caplog):
    circles, labels = three_obstacles
    start, goal = np.array([[0.0, 0.0875]]), np.array([[0.175, 0.0875]])
    with caplog.at_level(logging.INFO, logger="magman_drake.planning.rrt"):
        res = rrt_star_path(platform, circles, start, goal, MARGIN, seed=1, iterations=3000,
                            circle_labels=labels)
    msgs = [r.getMessage() for r in caplog.records if r.name == "magman_drake.planning.rrt"]
    assert res.exact and not res.straight
    assert res.path.ndim == 3 and res.path.shape[1:] == (1, 2)
    assert np.array_equal(res.path[0], start) and np.array_equal(res.path[-1], goal)
    plate, obs, pair = dense_check(res.path, circles, platform, MARGIN)
    assert plate >= 0 and obs >= -1e-9 and pair == np.inf
    # the reported exact minimum is attained up to the dense sampling resolution
    assert res.min_clearance_m - platform.ball_radius - MARGIN == pytest.approx(obs, abs=2e-4)
    assert res.min_clearance_m - platform.ball_radius - MARGIN >= -1e-9
    # the obstacle forces a detour: longer than the straight line, length consistent
    assert res.length_m > 0.175
    seg = np.linalg.norm(np.diff(res.path, axis=0).reshape(len(res.path) - 1, -1), axis=1)
    assert res.length_m == pytest.approx(seg.sum())
    assert res.ball_lengths_m[0] == pytest.approx(seg.sum())
    assert msgs and msgs[-1].startswith("RRT*: ") and "path length" in msgs[-1]
    assert res.iterations == 3000 and not res.time_limited and "3000 iterations" in msgs[-1]


def test_two_balls_swap_keeps_them_apart(platform):
    starts = np.array([[0.05, 0.0875], [0.125, 0.0875]])
    goals = starts[::-1].copy()
    res = rrt_star_path(platform, [], starts, goals, MARGIN, seed=0, iterations=3000)
    assert np.array_equal(res.path[0], starts) and np.array_equal(res.path[-1], goals)
    plate, obs, pair = dense_check(res.path, [], platform, MARGIN)
    assert plate >= 0 and pair >= -1e-9
    assert res.min_separation_m >= 2 * platform.ball_radius + MARGIN - 1e-9


def test_reproducible_with_fixed_seed(platform, three_obstacles):
    circles, _ = three_obstacles
    args = (platform, circles, [[0.0, 0.0875]], [[0.175, 0.0875]], MARGIN)
    a = rrt_star_path(*args, seed=7, iterations=300)
    b = rrt_star_path(*args, seed=7, iterations=300)
    assert a.iterations == b.iterations == 300 and not a.time_limited
    assert np.array_equal(a.path, b.path) and a.num_vertices == b.num_vertices
    c = rrt_star_path(*args, seed=8, iterations=300)
    assert c.raw_length_m != a.raw_length_m


def test_the_time_cap_stops_the_search_and_says_so(platform, three_obstacles, caplog):
    """A cap far below the iterations' time: the search stops at the cap (fewer iterations
    than asked), the result and a warning say so; a cap that does not bite leaves the
    result exactly the uncapped one."""
    circles, _ = three_obstacles
    args = (platform, circles, [[0.0, 0.0875]], [[0.175, 0.0875]], MARGIN)
    with caplog.at_level(logging.WARNING, logger="magman_drake.planning.rrt"):
        capped = rrt_star_path(*args, seed=3, iterations=10 ** 6, time_limit_s=0.2)
    assert capped.time_limited and 0 < capped.iterations < 10 ** 6
    warn = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warn) == 1 and "stopped by its time limit of 0.2 s after" in warn[0] \
        and f"{capped.iterations} of 1000000 iterations" in warn[0]
    free = rrt_star_path(*args, seed=3, iterations=500, time_limit_s=1000.0)
    ref = rrt_star_path(*args, seed=3, iterations=500)
    assert not free.time_limited and free.iterations == 500 and np.array_equal(free.path, ref.path)


def test_straight_line_when_it_is_free(platform):
    starts, goals = np.array([[0.0, 0.0], [0.0, 0.1]]), np.array([[0.1, 0.0], [0.1, 0.1]])
    res = rrt_star_path(platform, [], starts, goals, MARGIN)
    assert res.straight and res.iterations == 0 and not res.time_limited and res.path.shape == (2, 2, 2)
    assert res.length_m == pytest.approx(np.sqrt(2) * 0.1)


@pytest.mark.parametrize("case, expected", [
    ("goal_in_obstacle", "goal of ball 1 at [100.0, 100.0] mm is inside obstacles[0]"),
    ("start_near_obstacle", "start of ball 0 at [78.0, 100.0] mm is too close to obstacles[0]"),
    ("start_off_plate", "start of ball 0 at [-30.0, 0.0] mm is off the plate"),
    ("goals_overlap", "goal positions of balls 0 and 1 are 20.0 mm apart, need >= 25.0 mm"),
])
def test_invalid_start_or_goal_is_named(platform, case, expected):
    circles = [Circle(np.array([0.1, 0.1]), 0.01)]
    starts = np.array([[0.0, 0.0], [0.15, 0.0]])
    goals = np.array([[0.05, 0.15], [0.1, 0.1]])
    if case == "start_near_obstacle":
        starts[0] = [0.078, 0.1]
    elif case == "start_off_plate":
        starts[0] = [-0.03, 0.0]
    elif case == "goals_overlap":
        goals = np.array([[0.0, 0.15], [0.02, 0.15]])
    with pytest.raises(RrtError) as err:
        rrt_star_path(platform, circles, starts, goals, MARGIN, circle_labels=["obstacles[0]"])
    msg = str(err.value)
    assert expected in msg and "\n" not in msg


def test_walled_in_ball_raises(platform):
    # 12 circles on a ring: neighbouring centres 20.7 mm apart, the ball needs 27 mm from each
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = [Circle(np.array([0.1 + 0.04 * np.cos(a), 0.1 + 0.04 * np.sin(a)]), 0.012) for a in ang]
    with pytest.raises(RrtError, match=r"^no collision-free path found for 1 ball\(s\) by RRTstar in 2000 "
                                       r"iterations, safety margin 5 mm"):
        rrt_star_path(platform, ring, [[0.1, 0.1]], [[0.0, 0.0]], MARGIN, iterations=2000)


def test_bad_arguments_raise_one_line(platform):
    with pytest.raises(RrtError, match="must both be"):
        rrt_star_path(platform, [], [[0.0, 0.0]], [[0.1, 0.1], [0.0, 0.1]], MARGIN)
    with pytest.raises(RrtError, match="unknown path planner"):
        rrt_star_path(platform, [], [[0.0, 0.0]], [[0.1, 0.1]], MARGIN, planner="astar")
    for bad in (0, 2.5, True):
        with pytest.raises(RrtError, match="iterations must be an integer >= 1"):
            rrt_star_path(platform, [], [[0.0, 0.0]], [[0.1, 0.1]], MARGIN, iterations=bad)
    with pytest.raises(RrtError, match="time limit must be > 0 s"):
        rrt_star_path(platform, [], [[0.0, 0.0]], [[0.1, 0.1]], MARGIN, time_limit_s=0.0)


def _fd_error(x, horizon):
    """Max |central difference of the positions - velocity| at the interior knots [m/s]."""
    h = horizon / (x.shape[0] - 1)
    p, v = x[:, :, [0, 2]], x[:, :, [1, 3]]
    return np.max(np.abs((p[2:] - p[:-2]) / (2 * h) - v[1:-1]))


def _check_seed(make, path, horizon, n=201):
    """Ends exact with zero velocity; velocities are the derivative of the positions.

    ``make(N)`` returns the seed on N knots.  The finite-difference error must
    shrink when the knot spacing shrinks 8x (O(h^2) where the fit is C2, O(h) at
    the waypoints of a C1 fit) and be small against the speed.
    """
    x = make(n)
    assert x.shape == (n, path.shape[1], 4)
    assert np.array_equal(x[0][:, [0, 2]], path[0]) and np.array_equal(x[-1][:, [0, 2]], path[-1])
    assert np.all(x[0][:, [1, 3]] == 0) and np.all(x[-1][:, [1, 3]] == 0)
    fine = make(8 * n - 7)
    assert np.allclose(fine[::8], x, rtol=0, atol=1e-15)  # same function sampled 8x finer
    e1, e2 = _fd_error(x, horizon), _fd_error(fine, horizon)
    assert e2 <= 0.5 * e1
    assert e2 <= 0.01 * np.max(np.abs(x[:, :, [1, 3]]))
    return x


def test_seed_from_rrt_path(platform, three_obstacles):
    circles, _ = three_obstacles
    res = rrt_star_path(platform, circles, [[0.0, 0.0875]], [[0.175, 0.0875]], MARGIN, seed=2,
                        iterations=400)
    for method in ("cubic", "pchip"):  # the fits as functions, unchecked
        _check_seed(lambda n: seed_from_path(res.path, n, 1.0, method=method), res.path, 1.0)
    x, method = res.seed(201, 1.0, return_method=True)  # checked against the RRT* constraints
    assert method in ("cubic", "pchip", "linear")
    clearance = make_clearance(platform, circles, MARGIN)
    assert clearance.points_ok(x[:, :, [0, 2]])
    assert np.array_equal(x[0][:, [0, 2]], res.path[0]) and np.array_equal(x[-1][:, [0, 2]], res.path[-1])
    assert np.all(x[0][:, [1, 3]] == 0) and np.all(x[-1][:, [1, 3]] == 0)
    # the knots run along the path: first knot moves only a little (zero-velocity start)
    assert np.linalg.norm(x[1, 0, [0, 2]] - x[0, 0, [0, 2]]) < 1e-5


def test_seed_falls_back_to_a_shape_preserving_fit(platform):
    """An L-shaped path past an obstacle at the corner: the cubic spline overshoots into it."""
    path = np.array([[[0.0, 0.0]], [[0.1, 0.0]], [[0.1, 0.1]]])
    clearance = make_clearance(platform, [Circle(np.array([0.119, 0.05]), 0.003)], MARGIN)
    assert clearance.path_report(path)["valid"]
    with pytest.raises(RrtError, match="cubic fit"):
        seed_from_path(path, 101, 1.0, clearance=clearance, method="cubic")
    x = _check_seed(lambda n: seed_from_path(path, n, 1.0, clearance=clearance), path, 1.0)
    assert clearance.points_ok(x[:, :, [0, 2]])
    # PCHIP keeps each coordinate within its waypoint range on every interval
    assert x[:, 0, 0].max() <= 0.1 + 1e-15 and x[:, 0, 2].min() >= -1e-15
    xl = seed_from_path(path, 201, 1.0, method="linear")
    on_path = np.minimum(np.abs(xl[:, 0, 2]), np.abs(xl[:, 0, 0] - 0.1))
    assert np.max(on_path) < 1e-12


def test_seed_of_a_constant_path_and_two_balls():
    x = seed_from_path(np.array([[[0.05, 0.05], [0.1, 0.1]]]), 5, 1.0)
    assert np.allclose(x[:, 0], [0.05, 0, 0.05, 0]) and np.allclose(x[:, 1], [0.1, 0, 0.1, 0])
    path = np.array([[[0.0, 0.0], [0.1, 0.1]], [[0.05, 0.02], [0.1, 0.15]], [[0.1, 0.0], [0.1, 0.2]]])
    _check_seed(lambda n: seed_from_path(path, n, 2.0), path, 2.0)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_flat_checks_agree_with_the_array_checks_and_dense_sampling(platform, three_obstacles, m):
    """The plain-Python checks the OMPL callbacks use give the array methods' answer on random
    motions (1-3 balls among the circles of three obstacles), and a motion found valid is valid at
    2001 points along it."""
    circles, _ = three_obstacles
    clearance = make_clearance(platform, circles, MARGIN)
    assert clearance._flat(m)
    rng = np.random.default_rng(m)
    lo, hi = platform.plate_min - 0.01, platform.plate_max + 0.01
    s = np.linspace(0.0, 1.0, 2001)[:, None, None]
    outcomes = set()
    for _ in range(400):
        qa = rng.uniform(lo, hi, size=(m, 2))
        qb = qa + rng.normal(scale=0.04, size=(m, 2))
        flat = clearance.motion_ok_flat(list(qa.ravel()), list(qb.ravel()))
        assert flat == clearance.motion_ok(qa, qb)
        assert clearance.configuration_ok_flat(list(qa.ravel())) == clearance.configuration_ok(qa)
        if flat:
            assert clearance.points_ok(qa[None] + s * (qb - qa)[None])
        outcomes.add(flat)
    assert outcomes == {True, False}


def test_search_in_any_rectangle_keeps_a_platform_separation():
    # AcouMan-like: 50 mm workspace, 4 mm balls whose centres must stay 46 mm (+ 2 mm) apart
    c = Clearance(np.zeros((0, 2)), np.zeros(0), 0.004, 0.002, np.array([0.01, 0.01]), np.array([0.06, 0.06]),
                  separation_m=0.046)
    assert c.pair_required == pytest.approx(0.048)
    with pytest.raises(RrtError, match=r"40\.0 mm apart, need >= 48\.0 mm \(separation 46\.0 \+ safety margin 2\.0"):
        rrt_star_search(c, [[0.015, 0.03], [0.055, 0.03]], [[0.015, 0.02], [0.055, 0.04]])
    starts, goals = np.array([[0.012, 0.012], [0.058, 0.058]]), np.array([[0.012, 0.058], [0.058, 0.012]])
    res = rrt_star_search(c, starts, goals, seed=2, iterations=3000)
    assert not res.straight                      # straight, they would pass 0 mm apart
    d = np.linspace(0, 1, 400)[:, None, None]
    pts = np.concatenate([res.path[k] + d * (res.path[k + 1] - res.path[k]) for k in range(len(res.path) - 1)])
    assert np.linalg.norm(pts[:, 0] - pts[:, 1], axis=-1).min() >= 0.048 - 1e-9
    assert np.all(pts >= 0.01 - 1e-12) and np.all(pts <= 0.06 + 1e-12)
