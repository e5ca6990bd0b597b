"""Path generation (Section 2.1): C^2 fits, Eq. (4), arc length, the Elastic Band, scenario specs.

Every tolerance below is derived from the numbers it bounds (sampling step,
polynomial derivative bounds, floating-point rounding through the KKT solve);
the derivation is next to the assertion.
"""

import math
import re
import tomllib

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hil.errors import HilError, PathError
from hil.paths import (
    PATH_NAMES,
    Obstacle,
    Path,
    build_path,
    double_lane_change,
    elastic_band_path,
    get_path,
    path_from_spec,
    single_lane_change,
)
from hil.paths.band import solve_band
from hil.paths.elastic_band import DEFAULT_OBSTACLE
from hil.paths.maneuvers import double_lane_change_waypoints

EPS = np.finfo(float).eps
SPEED_MPS = 10.0  # the paper's simulation speed


def coefficient_error(path: Path) -> float:
    """Bound on the absolute rounding error of any fitted coefficient (m).

    The KKT system is equilibrated and solved by a backward-stable SVD
    least-squares solver, so the error of its scaled solution is at most
    (n+m) * cond * eps * |z_s|, and a coefficient's error at most its scale
    factor times that (computed by the solver, :func:`hil.paths.fit.solve_kkt`).
    """
    return path.fit.coefficient_error_m


def derivative_factor_sum(degree: int, order: int) -> float:
    """``sum_m m!/(m-order)!``: how much a coefficient error is amplified in the order-th t-derivative."""
    return float(sum(math.factorial(m) / math.factorial(m - order) for m in range(order, degree + 1)))


def all_paths():
    return [get_path(name) for name in PATH_NAMES]


@pytest.fixture(scope="module", params=PATH_NAMES)
def path(request):
    return get_path(request.param)


def curvature_slope(fit, lam, segment):
    """``d rho / d lambda`` of Eq. (4), analytic (quotient rule), on a given segment."""
    dx, dy = fit.derivative(lam, 1, segment=segment)
    ddx, ddy = fit.derivative(lam, 2, segment=segment)
    d3x, d3y = fit.derivative(lam, 3, segment=segment)
    num, den = dx * ddy - dy * ddx, dx * dx + dy * dy
    return (dx * d3y - dy * d3x) / den**1.5 - 3.0 * num * (dx * ddx + dy * ddy) / den**2.5


def table_curvature_jump_bound(p: Path) -> tuple[float, float]:
    """(largest table jump of curvature across a joint, the bound it must obey if rho is continuous).

    If rho is continuous, on both sides of a joint between table points
    lambda_i < joint < lambda_{i+1} the mean value theorem gives
    |rho_{i+1} - rho_i| <= sup|d rho/d lambda| * (lambda_{i+1} - lambda_i).
    sup|rho'| is taken on each segment on a grid 10x finer than the table
    (step delta), plus the grid's possible miss of the sup, max|rho''| * delta / 2,
    with rho'' estimated from differences of rho' on that grid.
    """
    fit = p.fit
    sup = 0.0
    for k in range(fit.n_segments):
        lo, hi = fit.breaks_m[k], fit.breaks_m[k + 1]
        n = max(3, int(math.ceil((hi - lo) / (p.lam_m[1] / 10))) + 1)
        grid = np.linspace(lo, hi, n)
        slope = curvature_slope(fit, grid, np.full(n, k))
        rho2 = np.max(np.abs(np.diff(slope))) / (grid[1] - grid[0])
        sup = max(sup, float(np.max(np.abs(slope)) + rho2 * (grid[1] - grid[0]) / 2))
    worst = 0.0
    for joint in fit.breaks_m[1:-1]:
        i = int(np.searchsorted(p.lam_m, joint, side="right")) - 1
        worst = max(worst, abs(p.curvature_1pm[i + 1] - p.curvature_1pm[i]))
    return worst, sup * (p.lam_m[1] - p.lam_m[0])


# --- step (d): C^2 continuity at joints ---------------------------------------------------------------


def test_fit_is_c2_at_every_joint(path):
    """Position, first and second derivative agree on both sides of each joint, to rounding.

    A joint value is sum_m c_m m!/(m-q)! t^(m-q) / h^q with t in {0, 1}; each side
    carries the coefficient error bound, so the jump is at most
    2 * coefficient_error * sum_m m!/(m-q)! / h_min^q.
    """
    fit = path.fit
    assert fit.n_segments > 1
    h_min = float(np.min(np.diff(fit.breaks_m)))
    for order in range(3):
        bound = 2 * coefficient_error(path) * derivative_factor_sum(fit.degree, order) / h_min**order
        assert np.max(np.abs(fit.joint_jumps(order))) <= bound, order


def test_sampled_curvature_has_no_jump_at_joints(path):
    """Across each joint the sampled curvature changes no more than its slope allows over one table step."""
    worst, bound = table_curvature_jump_bound(path)
    assert worst <= bound


def test_curvature_jump_check_catches_a_c1_only_fit():
    """The same check fails for a fit that is only C^1 (heading continuous, curvature not)."""
    p = build_path(double_lane_change_waypoints(), transition_m=8.75, smoothing_m=5.0, continuity_order=1)
    worst, bound = table_curvature_jump_bound(p)
    assert worst > 10 * bound


# --- Eq. (4) against finite differences of the sampled (x, y) -------------------------------------------


def test_eq4_matches_finite_differences_of_sampled_xy(path):
    """Eq. (4) with central differences of the table's (x, y) reproduces the table's curvature.

    The table is uniform in lambda with step h. Central differences have
    truncation errors |dx'| <= h^2/6 max|x'''| and |dx''| <= h^2/12 max|x''''|
    (same for y; both maxima from the polynomials, x''' on the grid plus
    max|x''''| h/2 for the grid's miss); rounding adds 2 e/(2h) and 4 e/h^2, with
    e the position error (Horner's rule: 2(degree+1) eps sum|c|, plus |r'| times
    the rounding of the lambda grid, 2 eps Lambda, plus 4 eps max|x| for the
    stencil's own additions). Stencils that straddle a joint
    are left out (x''' jumps there; the previous tests cover joints). The error
    propagates to rho = N / D^(3/2) (N = x'y'' - y'x'', D = x'^2 + y'^2) to first
    order as |dN| / D^1.5 + 1.5 |N| |dD| / D^2.5; second-order terms are ~1e-12
    relative and covered by a 1 % allowance.
    """
    fit = path.fit
    lam, x, y = path.lam_m, path.x_m, path.y_m
    h = lam[1] - lam[0]
    seg = fit.segment_index(lam)
    k_lo = np.array([fit.derivative(fit.breaks_m[k], 4, segment=k) for k in range(fit.n_segments)])
    k_hi = np.array([fit.derivative(fit.breaks_m[k + 1], 4, segment=k) for k in range(fit.n_segments)])
    m4 = np.max(np.abs(np.concatenate([k_lo, k_hi])), axis=0)  # x'''' is linear: sup at segment ends
    m3 = np.max(np.abs(np.stack(fit.derivative(lam, 3, segment=seg))), axis=1) + m4 * h / 2
    horner = 2 * (fit.degree + 1) * EPS * np.max(np.sum(np.abs(np.stack([fit.coeffs_x, fit.coeffs_y])), axis=2))
    dx, dy = fit.derivative(lam, 1)
    ddx, ddy = fit.derivative(lam, 2)
    # + 4 eps max|x|: the roundings of the stencil's own additions
    e_pos = horner + np.max(np.hypot(dx, dy)) * 2 * EPS * lam[-1] + 4 * EPS * np.max(np.abs(np.stack([x, y])))
    d1 = h**2 / 6 * m3 + e_pos / h  # bounds on the errors of x', y'
    d2 = h**2 / 12 * m4 + 4 * e_pos / h**2  # bounds on the errors of x'', y''

    i = np.arange(1, lam.size - 1)
    joints = fit.breaks_m[1:-1]
    straddle = np.zeros(i.size, bool)
    for j in joints:
        straddle |= (lam[i - 1] <= j) & (j <= lam[i + 1])
    i = i[~straddle]
    fdx = (x[i + 1] - x[i - 1]) / (2 * h)
    fdy = (y[i + 1] - y[i - 1]) / (2 * h)
    fddx = (x[i + 1] - 2 * x[i] + x[i - 1]) / h**2
    fddy = (y[i + 1] - 2 * y[i] + y[i - 1]) / h**2
    rho_fd = (fdx * fddy - fdy * fddx) / (fdx**2 + fdy**2) ** 1.5

    ax, ay, bx, by = np.abs(dx[i]), np.abs(dy[i]), np.abs(ddx[i]), np.abs(ddy[i])
    num = dx[i] * ddy[i] - dy[i] * ddx[i]
    den = dx[i] ** 2 + dy[i] ** 2
    d_num = by * d1[0] + ax * d2[1] + bx * d1[1] + ay * d2[0]
    d_den = 2 * (ax * d1[0] + ay * d1[1])
    bound = 1.01 * (d_num / den**1.5 + 1.5 * np.abs(num) * d_den / den**2.5)
    err = np.abs(rho_fd - path.curvature_1pm[i])
    assert np.all(err <= bound), float(np.max(err / bound))
    assert path.max_abs_curvature_1pm > 1e3 * float(np.max(bound))  # the check is far finer than the signal


def test_curvature_at_interpolates_the_table_and_is_zero_beyond_the_ends(path):
    s = path.s_m
    np.testing.assert_array_equal(path.curvature_at(s[::97]), path.curvature_1pm[::97])
    assert np.all(path.curvature_at(np.array([-50.0, -1e-9, path.length_m + 1e-6, path.length_m + 50])) == 0.0)
    assert np.shape(path.curvature_at(3.0)) == ()
    assert path.curvature_at(np.zeros((4, 5))).shape == (4, 5)


# --- arc length ---------------------------------------------------------------------------------------


def test_arc_length_of_a_straight_path_is_its_length():
    """Collinear waypoints fit exactly to a unit-speed line, so s_end = |P_end - P_0|.

    The only error is rounding: the speed |r'| = 1 carries at most the
    coefficient error (relative, since |c_1| ~ h) and the Gauss-Legendre
    cumulative sum adds ~3 eps per interval, so |L - 50| <= 50 (n * 3 eps + speed error).
    """
    p = build_path([(0.0, 0.0), (6.0, 8.0), (18.0, 24.0), (30.0, 40.0)])
    assert p.fit.n_segments == 1 and bool(p.fit.straight[0])
    speed_err = coefficient_error(p) / float(np.min(np.diff(p.fit.breaks_m)))
    bound = 50.0 * (p.s_m.size * 3 * EPS + speed_err)
    assert abs(p.length_m - 50.0) <= bound
    x, y, psi = p.pose_at(np.array([25.0]))
    assert abs(x[0] - 15.0) <= 1e-9 * 50 and abs(y[0] - 20.0) <= 1e-9 * 50
    assert abs(psi[0] - math.atan2(4, 3)) <= 1e-12


def test_arc_length_matches_a_fine_polyline_of_the_fit():
    """s(Lambda) by Gauss-Legendre equals the length of a 10x finer polyline of the fit within the chord deficit.

    A chord over a parameter step delta of a curve of curvature rho is shorter
    than its arc by at most rho^2 delta^3 / 24, so the polyline is shorter by at
    most rho_max^2 delta^2 L / 24 (plus rounding of the sum, n eps L).
    """
    p = double_lane_change()
    delta = (p.lam_m[1] - p.lam_m[0]) / 10
    lam = np.linspace(0.0, p.lam_m[-1], int(round(p.lam_m[-1] / delta)) + 1)
    x, y = p.fit.derivative(lam, 0)
    polyline = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
    deficit = p.max_abs_curvature_1pm**2 * (lam[1] - lam[0]) ** 2 * p.length_m / 24
    rounding = lam.size * 4 * EPS * p.length_m
    assert -rounding <= p.length_m - polyline <= deficit + rounding


# --- the maneuvers ------------------------------------------------------------------------------------


def test_every_path_starts_at_origin_heading_along_x(path):
    """Clamped start: (0, 0), heading 0, curvature 0 (to the coefficient rounding)."""
    x, y, psi = path.pose_at(0.0)
    tol = 6 * coefficient_error(path)
    assert abs(x) <= tol and abs(y) <= tol and abs(psi) <= tol
    assert abs(path.curvature_1pm[0]) <= 1e-9


def test_pose_continues_straight_beyond_the_ends(path):
    x_e, y_e, psi_e = path.x_m[-1], path.y_m[-1], path.heading_rad[-1]
    x, y, psi = path.pose_at(np.array([path.length_m + 20.0, -5.0]))
    assert x[0] == pytest.approx(x_e + 20 * math.cos(psi_e), abs=1e-9)
    assert y[0] == pytest.approx(y_e + 20 * math.sin(psi_e), abs=1e-9)
    assert psi[0] == psi_e
    assert x[1] == pytest.approx(path.x_m[0] - 5 * math.cos(path.heading_rad[0]), abs=1e-9)


@pytest.mark.parametrize("maker, end_y", [(single_lane_change, 3.5), (double_lane_change, 0.0)])
def test_lane_changes_geometry_and_comfort(maker, end_y):
    """Straight 20 m lead-in, the documented end offset, and V^2 rho <= 3 m/s^2 at 10 m/s (the design brief)."""
    p = maker()
    lead = p.s_m <= 20.0
    assert np.max(np.abs(p.curvature_1pm[lead])) <= 1e-9
    assert abs(p.y_m[-1] - end_y) <= 6 * coefficient_error(p)
    assert abs(p.heading_rad[-1]) <= 1e-9
    assert 100.0 <= p.length_m <= 150.0
    assert p.max_lateral_accel_mps2(SPEED_MPS) <= 3.0


def test_default_paths_are_cached_and_immutable():
    assert get_path("single_lane_change") is get_path("single_lane_change")
    assert elastic_band_path() is elastic_band_path()
    p = get_path("double_lane_change")
    for arr in (p.s_m, p.curvature_1pm, p.x_m, p.waypoints, p.fit.coeffs_x):
        with pytest.raises(ValueError):
            arr[0] = 1.0
    with pytest.raises(AttributeError):
        p.name = "other"  # frozen dataclass


# --- the Elastic Band ---------------------------------------------------------------------------------


def test_elastic_band_clears_the_obstacle_by_its_margin():
    """Every point of the path, not only the table samples, is at least margin_m from the obstacle surface.

    Between samples (at most ds apart) a point is within ds/2 of a sample, and
    distance is 1-Lipschitz, so it is no closer than (sample distance - ds/2).
    """
    margin = 1.0
    p = elastic_band_path(margin_m=margin)
    ob = DEFAULT_OBSTACLE
    clearance = np.hypot(p.x_m - ob.x_m, p.y_m - ob.y_m) - ob.radius_m
    ds = float(np.max(np.diff(p.s_m)))
    assert float(np.min(clearance)) - ds / 2 >= margin
    # and it does go round: at the obstacle it passes on the left, beyond radius + margin
    assert float(np.interp(ob.x_m, p.x_m, p.y_m)) >= ob.radius_m + margin


def test_elastic_band_is_straight_outside_20_to_50_m():
    """Outside 20-50 m the path is the straight reference y = 0, heading 0, to rounding.

    There the fit's segments are constrained straight lines through (0, 0) and
    (100, 0) with heading 0, so y and y' are pure rounding: |y| <= (degree+1)
    coefficient_error and |heading| <= sum_m m * coefficient_error / h_min.
    """
    p = elastic_band_path()
    out = (p.x_m <= 20.0) | (p.x_m >= 50.0)
    inside = ~out
    err = coefficient_error(p)
    assert np.max(np.abs(p.y_m[out])) <= (p.fit.degree + 1) * err
    h_min = float(np.min(np.diff(p.fit.breaks_m)))
    assert np.max(np.abs(p.heading_rad[out])) <= derivative_factor_sum(p.fit.degree, 1) * err / h_min
    assert np.max(p.y_m[inside]) > 1.0  # the deviation is there, between 20 and 50 m


def test_elastic_band_equilibrium_force_balance():
    """At convergence the residual force is bounded by the last step: |F| <= (mu + 2 |H|) |step|.

    F_new = F_old + int H dp = -(H + mu) step + int H dp, so |F_new| <= (mu + 2 sup|H|) |step|
    with |step|_2 <= sqrt(2 m) tol; |H| <= 4 k_s (springs, Gershgorin) + k_r (1 + (d_0 + r) / (r + c_min))
    (repulsion: normal stiffness k_r, tangential (d_0 - c)/dist k_r).
    """
    x = np.linspace(0.0, 60.0, 61)
    nodes = np.column_stack([x, np.where(np.abs(x - 30) < 1.5, 1.6, 0.0)])
    free = np.abs(x - 30.0) < 12
    ob = Obstacle(30.0, 0.0, 0.5)
    tol = 1e-7
    band = solve_band(
        nodes, free, [ob], contraction_gain=1.0, repulsion_gain=0.01, influence_m=8.0, spacing_m=1.0, tol_m=tol
    )
    h_max = 4 * band.spring_stiffness_n_per_m + band.repulsion_stiffness_n_per_m * (
        1 + (8.0 + 0.5) / (0.5 + band.min_clearance_m)
    )
    m = int(np.count_nonzero(free))
    assert band.max_force <= (band.damping + 2 * h_max) * math.sqrt(2 * m) * tol
    np.testing.assert_array_equal(band.nodes_m[~free], nodes[~free])  # fixed nodes stayed put
    assert band.min_clearance_m > 1.0


def test_elastic_band_iteration_cap_raises():
    with pytest.raises(PathError, match="did not converge"):
        elastic_band_path(max_iterations=2)


@pytest.mark.parametrize(
    "obstacle",
    [Obstacle(40.0, -0.5, 0.8), Obstacle(30.0, 0.4, 0.5), Obstacle(35.0, 0.0, 2.0)],
    ids=["right_of_road", "left_of_road", "large_on_road"],
)
def test_elastic_band_avoids_other_obstacles_on_the_correct_side(obstacle):
    """Other obstacles are cleared too (the automatic repulsion gain), on the side away from their centre."""
    p = elastic_band_path(obstacle)
    clearance = np.hypot(p.x_m - obstacle.x_m, p.y_m - obstacle.y_m) - obstacle.radius_m
    assert float(np.min(clearance)) - float(np.max(np.diff(p.s_m))) / 2 >= 1.0
    side = np.sign(np.interp(obstacle.x_m, p.x_m, p.y_m) - obstacle.y_m)
    assert side == (1.0 if obstacle.y_m <= 0 else -1.0)


# --- random waypoints: properties ---------------------------------------------------------------------


@st.composite
def waypoint_lists(draw):
    n = draw(st.integers(min_value=3, max_value=6))
    steps = draw(st.lists(st.floats(10.0, 30.0), min_size=n - 1, max_size=n - 1))
    ys = draw(st.lists(st.floats(-4.0, 4.0), min_size=n, max_size=n))
    x = np.concatenate([[0.0], np.cumsum(steps)])
    return np.column_stack([x, ys])


@settings(max_examples=25, deadline=None)
@given(waypoint_lists())
# Found by hypothesis: almost collinear waypoints make the constraints nearly dependent.
@example(wp=np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 1.15384594e-07]]))
def test_random_waypoints_give_c2_fits_that_start_and_end_on_them(wp):
    p = build_path(wp)
    fit = p.fit
    h_min = float(np.min(np.diff(fit.breaks_m)))
    err = coefficient_error(p)
    for order in range(3):
        if fit.n_segments > 1:
            bound = 2 * err * derivative_factor_sum(fit.degree, order) / h_min**order
            assert np.max(np.abs(fit.joint_jumps(order))) <= bound
    assert np.hypot(p.x_m[0] - wp[0, 0], p.y_m[0] - wp[0, 1]) <= 2 * 6 * err
    assert np.hypot(p.x_m[-1] - wp[-1, 0], p.y_m[-1] - wp[-1, 1]) <= 2 * 6 * err
    worst, bound = table_curvature_jump_bound(p)
    assert worst <= bound


# --- names and scenario specs -------------------------------------------------------------------------


def test_unknown_path_name_lists_the_valid_ones():
    with pytest.raises(PathError) as info:
        get_path("figure_eight")
    for name in PATH_NAMES:
        assert name in str(info.value)
    assert issubclass(PathError, HilError)


def test_specs_build_the_same_paths_as_the_api():
    assert path_from_spec({"maneuver": "double_lane_change"}) is double_lane_change()
    toml = """
    [path]
    name = "dodge"
    [path.elastic_band]
    length_m = 100
    obstacles = [{x_m = 35, y_m = 0, radius_m = 0.5}]
    """
    p = path_from_spec(tomllib.loads(toml)["path"])
    assert p.name == "dodge"
    np.testing.assert_array_equal(p.curvature_1pm, elastic_band_path().curvature_1pm)
    w = path_from_spec({"waypoints": [[0, 0], [40, 0], [80, 4], [120, 4]], "transition_m": 12.0})
    assert w.name == "waypoints" and w.length_m > 120.0
    renamed = path_from_spec({"maneuver": "single_lane_change", "name": "slc", "lane_offset_m": 3.0})
    assert renamed.name == "slc" and abs(renamed.y_m[-1] - 3.0) < 1e-9


@pytest.mark.parametrize(
    "spec, message",
    [
        ("not a table", "must be a table"),
        ({}, "exactly one of"),
        ({"maneuver": "single_lane_change", "waypoints": [[0, 0], [1, 0]]}, "exactly one of"),
        ({"maneuver": "u_turn"}, "valid names: single_lane_change, double_lane_change, elastic_band"),
        ({"maneuver": "single_lane_change", "lane_width": 3}, "unknown key(s) lane_width"),
        ({"maneuver": "single_lane_change", "lane_offset_m": "3.5"}, "must be a number"),
        ({"maneuver": "single_lane_change", "lane_offset_m": -1}, "positive"),
        ({"maneuver": "single_lane_change", "blend_m": 30}, "blend_m below half"),
        ({"waypoints": [[0, 0]]}, "at least 2 waypoints"),
        ({"waypoints": [[0, 0], [float("nan"), 1]]}, "finite"),
        ({"waypoints": [[0, 0], [float("inf"), 1]]}, "finite"),
        ({"waypoints": [[0, 0], [0, 0], [5, 0]]}, "closer than"),
        ({"waypoints": [[0, 0], [10, 0], [0, 0]]}, "reverses"),
        ({"waypoints": [[0, 0], [10]]}, "pairs"),
        ({"waypoints": [[0, 0], [10, True]]}, "must be a number"),
        ({"waypoints": [[0, 0], [10, 0]], "smoothing": 3}, "unknown key(s) smoothing"),
        ({"waypoints": [[0, 0], [10, 0]], "dense_step_m": 0}, "positive"),
        ({"elastic_band": {"obstacles": [{"x_m": 35, "y_m": 0}]}}, "missing radius_m"),
        ({"elastic_band": {"obstacles": [{"x_m": 35, "y_m": 0, "radius_m": -1}]}}, "radius_m must be positive"),
        ({"elastic_band": {"obstacles": [{"x_m": 35, "y_m": 0, "radius_m": 1, "z_m": 0}]}}, "unknown key(s) z_m"),
        ({"elastic_band": {"obstacles": [{"x_m": 135, "y_m": 0, "radius_m": 1}]}}, "not on the 0-100"),
        ({"elastic_band": {"obstacles": []}}, "non-empty list"),
        ({"elastic_band": {"length_m": True}}, "must be a number"),
        ({"elastic_band": {"margin_m": 9.0}}, "must exceed margin_m"),
        ({"elastic_band": {"repulsion_gain": 1e-4}}, "inside the 1.0 m margin"),
        ({"elastic_band": "x"}, "must be a table"),
        ({"elastic_band": {}, "margin_m": 1.0}, "put it in"),
        ({"maneuver": "elastic_band", "obstacles": [{"x_m": 35, "y_m": 0, "radius_m": 0}]}, "positive"),
        ({"name": 3, "maneuver": "double_lane_change"}, "non-empty string"),
    ],
)
def test_bad_specs_raise_path_error(spec, message):
    with pytest.raises(PathError, match=re.escape(message)):
        path_from_spec(spec)


def test_bad_api_arguments_raise_path_error():
    with pytest.raises(PathError, match="obstacles must be Obstacle"):
        elastic_band_path([(35, 0, 1)])
    with pytest.raises(PathError, match="no parameter"):
        get_path("double_lane_change", hold=3)
    with pytest.raises(PathError, match="at least 2"):
        build_path([[0.0, 0.0]])
