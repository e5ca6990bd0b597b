"""Linear path-tracking model of the paper's Section 2.2 (Eqs. 1-5, Table 1).

State ``x = [beta, r, dpsi_p, e_y]`` (side-slip angle in rad, yaw rate in
rad/s, heading error in rad, path-tracking error at the preview point in m),
input ``u = delta_f`` (front road-wheel angle in rad; the vehicle is
front-wheel steer only), disturbance ``rho_ref`` (path curvature in 1/m),
Eq. (5)::

    dx/dt = A(V) x + B_u(V) delta_f + B_rho(V) rho_ref        (5)

The yaw-moment disturbance ``M_zd`` of Eq. (5) is kept as an optional third
input column; the paper ignores it. The plant the simulator runs need not be the
controller's nominal model (:class:`PlantSpec`, :class:`DiscretePlant`): other
parameters and speed, a steering actuator lag, unknown disturbances (a steering
offset, ``M_zd``, a lateral force ``F_y`` at the CG) and e_y sensor noise.

Sign convention: ``e_y > 0`` means the preview point lies to the left of the
path; a positive ``delta_f`` steers left and increases ``e_y``.

Note on Table 1's vehicle: ``C_r l_r - C_f l_f < 0``, so it *oversteers* and its
lateral dynamics are open-loop unstable above the critical speed
``V_crit = sqrt(C_f C_r L^2 / (M (C_f l_f - C_r l_r)))`` = 14.97 m/s
(:meth:`VehicleParams.critical_speed_mps`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from hil.errors import ModelError

__all__ = [
    "VehicleParams",
    "PathTrackingModel",
    "DiscreteModel",
    "TABLE1",
    "ActuatorSpec",
    "SensorSpec",
    "PlantSpec",
    "DiscretePlant",
    "VEHICLE_KEYS",
]


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle parameters of Table 1, in SI units.

    Parameters
    ----------
    c_f_n_per_rad, c_r_n_per_rad
        Front and rear tyre cornering stiffness C_f, C_r (N/rad).
    l_f_m, l_r_m
        Distances from the centre of gravity to the front and rear axle (m).
    mass_kg
        Vehicle mass M (kg).
    i_z_kg_m2
        Yaw moment of inertia I_z (kg m^2).
    preview_gain_s
        Preview distance scheduling constant K (s): ``l_s = K V`` (Section 2.2,
        "the preview distance l_s is chosen to be a linear function of vehicle
        speed"). Table 1 lists K without a value; 0.5 s is this rig's choice.
    """

    c_f_n_per_rad: float = 195_000.0
    c_r_n_per_rad: float = 50_000.0
    l_f_m: float = 1.3008
    l_r_m: float = 1.5453
    mass_kg: float = 1997.6
    i_z_kg_m2: float = 3728.0
    preview_gain_s: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ModelError(f"vehicle parameter {f.name} must be a finite number, got {value!r}")
            if value <= 0:
                raise ModelError(f"vehicle parameter {f.name} must be positive, got {value!r}")

    @property
    def wheelbase_m(self) -> float:
        return self.l_f_m + self.l_r_m

    def preview_distance_m(self, speed_mps: float) -> float:
        """Preview distance ``l_s = K V`` (m)."""
        return self.preview_gain_s * speed_mps

    def critical_speed_mps(self) -> float:
        """Speed above which the oversteering single-track model is unstable (m/s).

        ``inf`` for an understeering or neutral vehicle.
        """
        k = self.c_f_n_per_rad * self.l_f_m - self.c_r_n_per_rad * self.l_r_m
        if k <= 0:
            return math.inf
        return math.sqrt(self.c_f_n_per_rad * self.c_r_n_per_rad * self.wheelbase_m**2 / (self.mass_kg * k))


TABLE1 = VehicleParams()
"""The parameter values of the paper's Table 1."""


def _check_speed(speed_mps: float) -> float:
    try:
        v = float(speed_mps)
    except (TypeError, ValueError):
        raise ModelError(f"speed must be a number in m/s, got {speed_mps!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ModelError(f"speed must be a finite positive number in m/s, got {speed_mps!r}")
    return v


@dataclass(frozen=True)
class PathTrackingModel:
    """Continuous-time model of Eq. (5) at a fixed speed.

    Attributes
    ----------
    a, b_u, b_rho, b_mz, b_fy, c
        ``A`` (4x4), input column for ``delta_f`` (4,), curvature column (4,),
        yaw-moment column (4,), lateral-force column (4,), output row selecting ``e_y`` (4,).
    """

    params: VehicleParams
    speed_mps: float
    a: np.ndarray = field(repr=False)
    b_u: np.ndarray = field(repr=False)
    b_rho: np.ndarray = field(repr=False)
    b_mz: np.ndarray = field(repr=False)
    b_fy: np.ndarray = field(repr=False)
    c: np.ndarray = field(repr=False)

    STATE_NAMES = ("beta_rad", "r_rad_s", "dpsi_rad", "e_y_m")

    @classmethod
    def at_speed(cls, speed_mps: float, params: VehicleParams = TABLE1) -> "PathTrackingModel":
        """Build Eq. (5) for speed ``V`` (m/s) and ``l_s = K V``."""
        v = _check_speed(speed_mps)
        p = params
        cf, cr, lf, lr, m, iz = (p.c_f_n_per_rad, p.c_r_n_per_rad, p.l_f_m, p.l_r_m, p.mass_kg, p.i_z_kg_m2)
        ls = p.preview_distance_m(v)
        a = np.array(
            [
                [(-cf - cr) / (m * v), -1.0 + (cr * lr - cf * lf) / (m * v**2), 0.0, 0.0],
                [(cr * lr - cf * lf) / iz, (-cf * lf**2 - cr * lr**2) / (iz * v), 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [v, ls, v, 0.0],
            ]
        )
        b_u = np.array([cf / (m * v), cf * lf / iz, 0.0, 0.0])
        b_rho = np.array([0.0, 0.0, -v, -ls * v])
        b_mz = np.array([0.0, 1.0 / iz, 0.0, 0.0])
        # A lateral force F_y at the CG: M V (beta' + r) = sum F_y (the first row of Eq. 1),
        # so F_y enters beta' as 1 / (M V) and, acting at the CG, adds no yaw moment.
        b_fy = np.array([1.0 / (m * v), 0.0, 0.0, 0.0])
        c = np.array([0.0, 0.0, 0.0, 1.0])
        for arr in (a, b_u, b_rho, b_mz, b_fy):
            arr.setflags(write=False)
        c.setflags(write=False)
        return cls(params=p, speed_mps=v, a=a, b_u=b_u, b_rho=b_rho, b_mz=b_mz, b_fy=b_fy, c=c)

    @property
    def preview_distance_m(self) -> float:
        return self.params.preview_distance_m(self.speed_mps)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``G_n(s) = e_y / delta_f`` as ``(num, den)`` polynomial coefficients (highest power first).

        Computed in closed form from the block structure of Eq. (5): with
        ``G_beta(s), G_r(s)`` the single-track responses of Eq. (1),
        ``e_y = (V s G_beta + (l_s s + V) G_r) / s^2 delta_f``.
        """
        a2 = self.a[:2, :2]
        b2 = self.b_u[:2]
        v, ls = self.speed_mps, self.preview_distance_m
        # det(sI - A2) = s^2 - tr s + det
        den2 = np.array([1.0, -np.trace(a2), np.linalg.det(a2)])
        # adj(sI - A2) b2: beta numerator and r numerator
        num_beta = np.array([b2[0], -a2[1, 1] * b2[0] + a2[0, 1] * b2[1]])
        num_r = np.array([b2[1], a2[1, 0] * b2[0] - a2[0, 0] * b2[1]])
        num = np.polyadd(np.polymul([v, 0.0], num_beta), np.polymul([ls, v], num_r))
        den = np.polymul(den2, [1.0, 0.0, 0.0])
        return np.trim_zeros(num, "f"), den

    def discretize(self, dt_s: float) -> "DiscreteModel":
        """Exact zero-order-hold discretization at step ``dt_s`` (s).

        Uses the block-matrix exponential ``expm([[A, B], [0, 0]] dt)``, so
        ``A_d = e^{A dt}`` and ``B_d = int_0^dt e^{A t} dt B`` for the inputs
        ``[delta_f, rho_ref, M_zd]`` held constant over each step.
        """
        dt = float(dt_s)
        if not math.isfinite(dt) or dt <= 0:
            raise ModelError(f"time step must be a finite positive number in s, got {dt_s!r}")
        n = 4
        b = np.column_stack([self.b_u, self.b_rho, self.b_mz])
        big = np.zeros((n + 3, n + 3))
        big[:n, :n] = self.a
        big[:n, n:] = b
        from scipy.linalg import expm  # here, not at import: `hil --help` and the CLI's parsers need no scipy

        phi = expm(big * dt)
        return DiscreteModel(
            continuous=self, dt_s=dt, a_d=phi[:n, :n], b_u_d=phi[:n, n], b_rho_d=phi[:n, n + 1], b_mz_d=phi[:n, n + 2]
        )


@dataclass(frozen=True)
class DiscreteModel:
    """Zero-order-hold discretization of :class:`PathTrackingModel` at ``dt_s``.

    ``x[k+1] = a_d x[k] + b_u_d delta_f[k] + b_rho_d rho[k] (+ b_mz_d M_zd[k])``.
    Works on a single state of shape ``(4,)`` or a batch of shape ``(B, 4)``.
    """

    continuous: PathTrackingModel
    dt_s: float
    a_d: np.ndarray = field(repr=False)
    b_u_d: np.ndarray = field(repr=False)
    b_rho_d: np.ndarray = field(repr=False)
    b_mz_d: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        # [A_d^T; b_u_d; b_rho_d] so that one matmul of [x, delta_f, rho] advances a whole batch.
        m = np.vstack([self.a_d.T, self.b_u_d, self.b_rho_d])
        m.setflags(write=False)
        object.__setattr__(self, "_step_matrix", m)

    @property
    def step_matrix(self) -> np.ndarray:
        """``[A_d^T; b_u_d; b_rho_d]`` (6 x 4, read-only): :meth:`step` is ``[x, delta_f, rho] @ step_matrix``."""
        return self._step_matrix

    def step(self, x: np.ndarray, delta_f: np.ndarray | float, rho: np.ndarray | float) -> np.ndarray:
        """One step of the plant: returns ``x[k+1]`` for a state ``(4,)`` or a batch ``(B, 4)``."""
        z = np.empty(np.shape(x)[:-1] + (6,))
        z[..., :4] = x
        z[..., 4] = delta_f
        z[..., 5] = rho
        return z @ self._step_matrix

    @staticmethod
    def output(x: np.ndarray) -> np.ndarray:
        """``e_y`` (m) of a state or batch of states."""
        return x[..., 3]


#: Keys of a vehicle table (``[plant.vehicle]``, ``[controller.model]``): the Table 1
#: parameters of :class:`VehicleParams` and the speed.
VEHICLE_KEYS = ("c_f_n_per_rad", "c_r_n_per_rad", "l_f_m", "l_r_m", "mass_kg", "i_z_kg_m2", "speed_mps")


def _non_negative(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ModelError(f"{what} must be a finite non-negative number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ActuatorSpec:
    """Steering actuator of the plant (``[plant.actuator]``).

    Parameters
    ----------
    lag_s
        Time constant of a first-order lag from the commanded to the applied road-wheel
        angle, ``tau d(delta_a)/dt = delta_cmd - delta_a`` (s); 0 for none.
    """

    lag_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lag_s", _non_negative(self.lag_s, "actuator lag_s"))


@dataclass(frozen=True)
class SensorSpec:
    """e_y sensor of the plant (``[plant.sensor]``).

    Parameters
    ----------
    e_y_noise_std_m
        Standard deviation of white Gaussian noise added to the e_y the controller
        receives (m); the plant's state is not affected.
    seed
        Seed of the noise's :func:`numpy.random.default_rng` (reproducible per run).
    """

    e_y_noise_std_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "e_y_noise_std_m", _non_negative(self.e_y_noise_std_m, "sensor e_y_noise_std_m"))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ModelError(f"sensor seed must be a non-negative integer, got {self.seed!r}")

    def noise(self, n_steps: int) -> np.ndarray:
        """The noise of one run, one sample per step (m): the same for the same seed."""
        if self.e_y_noise_std_m == 0:
            return np.zeros(n_steps)
        return np.random.default_rng(self.seed).normal(0.0, self.e_y_noise_std_m, n_steps)


@dataclass(frozen=True)
class PlantSpec:
    """The simulated vehicle, which need not be the controller's nominal model.

    ``None`` fields default to the controller's: a scenario's ``[plant.vehicle]``
    keys override the nominal ``[controller.model]`` ones, key by key.

    Parameters
    ----------
    params
        The plant's Table 1 parameters (``None``: the controller's nominal ones).
    speed_mps
        The plant's speed (m/s; ``None``: the controller's).
    actuator, sensor
        Steering lag and e_y noise.
    """

    params: VehicleParams | None = None
    speed_mps: float | None = None
    actuator: ActuatorSpec = field(default_factory=ActuatorSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)

    def __post_init__(self) -> None:
        if self.params is not None and not isinstance(self.params, VehicleParams):
            raise ModelError(f"plant params must be VehicleParams, got {type(self.params).__name__}")
        if self.speed_mps is not None:
            object.__setattr__(self, "speed_mps", _check_speed(self.speed_mps))

    def resolve(self, nominal: VehicleParams, nominal_speed_mps: float) -> tuple[VehicleParams, float]:
        """``(params, speed)`` of the plant given the controller's nominal ones."""
        return (self.params or nominal, self.speed_mps or nominal_speed_mps)


class DiscretePlant:
    """The plant of a :class:`PlantSpec`: exact ZOH of Eq. (5) with actuator lag and disturbance inputs.

    State ``[beta, r, dpsi_p, e_y]``, plus the applied angle ``delta_a`` when the
    actuator has a lag (the lag is then part of the discretized system, so the
    lagged angle is exact under the ZOH). Inputs per step: the command reaching
    the plant, the curvature, and optionally the unknown disturbances
    ``w = [delta_off (rad), M_zd (N m), F_y (N)]`` -- the steering offset added to
    the applied road-wheel angle (column ``b_u``), the yaw moment (``b_mz``) and
    the lateral force at the CG (``b_fy``) -- all held over the step.

    Without lag and disturbances, :meth:`step` is :meth:`DiscreteModel.step` itself.
    """

    def __init__(self, params: VehicleParams, speed_mps: float, dt_s: float, lag_s: float = 0.0) -> None:
        self.model = PathTrackingModel.at_speed(speed_mps, params)
        self.base = self.model.discretize(dt_s)
        self.dt_s, self.lag_s = float(dt_s), float(lag_s)
        m = self.model
        n = 4 if lag_s == 0 else 5
        a = np.zeros((n, n))
        a[:4, :4] = m.a
        cols = np.zeros((n, 5))  # inputs: command, rho, delta_off, M_zd, F_y
        cols[:4, 1], cols[:4, 2], cols[:4, 3], cols[:4, 4] = m.b_rho, m.b_u, m.b_mz, m.b_fy
        if lag_s == 0:
            cols[:4, 0] = m.b_u
        else:
            a[:4, 4] = m.b_u
            a[4, 4] = -1.0 / lag_s
            cols[4, 0] = 1.0 / lag_s
        big = np.zeros((n + 5, n + 5))
        big[:n, :n], big[:n, n:] = a, cols
        from scipy.linalg import expm  # here, not at import (see PathTrackingModel.discretize)

        phi = expm(big * dt_s)
        self.n_states = n
        self._full = np.vstack([phi[:n, :n].T, phi[:n, n:].T])  # z = [x, u, rho, w] -> x[k+1]
        self._full.setflags(write=False)
        self._lag_only = self._full[: n + 2]

    def step_matrix(self, disturbed: bool = False) -> np.ndarray:
        """The matrix :meth:`step` multiplies (read-only): ``x[k+1] = [x, delta_f, rho(, w)] @ M``.

        ``disturbed``: with the three disturbance rows (``w`` given to :meth:`step`).
        """
        if self.n_states == 4 and not disturbed:
            return self.base.step_matrix
        return self._full if disturbed else self._lag_only

    def step(self, x: np.ndarray, delta_f: np.ndarray | float, rho: np.ndarray | float,
             w: np.ndarray | None = None) -> np.ndarray:
        """``x[k+1]`` for a state ``(n_states,)`` or batch ``(B, n_states)``; ``w`` of shape ``(..., 3)``."""
        if self.n_states == 4 and w is None:
            return self.base.step(x, delta_f, rho)
        n = self.n_states
        z = np.empty(np.shape(x)[:-1] + (n + (2 if w is None else 5),))
        z[..., :n] = x
        z[..., n] = delta_f
        z[..., n + 1] = rho
        if w is None:
            return z @ self._lag_only
        z[..., n + 2:] = w
        return z @ self._full
