"""The kernel's parameter records (mirrors of the C structs in ``_kernel.c``) filled from the Python objects.

Every number the kernel uses is read from the very objects the simulator and
the ECU process step (:func:`hil.sim.closed_loop.batch_controllers`, i.e.
:func:`hil.control.factory.make_controller`, :class:`hil.model.DiscretePlant`,
the quantizers): no gain, filter coefficient or matrix is derived a second time
here. A predictor's filter for a delay comes from the object's own
:meth:`set_delay_steps` (:class:`Designs`), also when the delay estimate moves
mid-run.

Adding a controller to the kernel: write ``_pack_<name>`` filling
:class:`Ctrl` from the object, list it in :data:`PACKERS`, and add its step to
``ctrl_update`` in ``_kernel.c``. Adding a plant input: a row of
:class:`Plant`'s ``b_w`` and its column in :class:`Run`'s ``w``.
"""

from __future__ import annotations

import ctypes
import math
import time
from collections.abc import Callable

import numpy as np

from hil.can.enums import CMD_AGE_NONE
from hil.errors import SimulationError
from hil.quantize import UniformQuantizer
from hil.sim.kernel_lib import DESIGN_FN

__all__ = ["Lti4", "Plant", "Ctrl", "Quant", "Run", "PACKERS", "DESIGN_FN", "Designs", "pack_lti4", "pack_plant",
           "pack_controller", "pack_quantizer", "KIND"]

Q_MAX = 8
NX_MAX = 5
W_MAX = 3
LAG_MAX = 8
_d = ctypes.c_double
_i = ctypes.c_int64
_p = ctypes.c_void_p

#: Controller kinds (the C enum).
KIND = {"pid": 0, "cdob": 1, "cdob_pid": 2, "smith": 3, "fsp_pid": 4, "rcdob_pid": 5}
#: Error codes of ``hil_kernel_run``.
ERRORS = {-1: "out of memory", -2: "a bad parameter record", -3: "a delay's filter design failed"}


class Lti4(ctypes.Structure):
    _fields_ = [("a", _d * 16), ("b_u", _d * 4), ("b_rho", _d * 4)]


class Plant(ctypes.Structure):
    _fields_ = [("n", _i), ("n_w", _i), ("a", _d * (NX_MAX * NX_MAX)), ("b_u", _d * NX_MAX), ("b_rho", _d * NX_MAX),
                ("b_w", (_d * NX_MAX) * W_MAX)]


class Ctrl(ctypes.Structure):
    _fields_ = [("kind", _i), ("kp", _d), ("ki_dt", _d), ("kd_gain", _d), ("d_pole", _d),
                ("max_angle_rad", _d), ("max_rate_rad_s", _d), ("dt_s", _d), ("model", Lti4),
                ("q_order", _i), ("q_b", _d * (Q_MAX + 1)), ("q_a", _d * (Q_MAX + 1)),
                ("delay_steps", _i), ("max_delay_steps", _i),
                ("lag_order", _i), ("lag_gain", _d), ("weights", _d * 3), ("p_bar", _p), ("p_len", _i),
                ("p_capacity", _i), ("de_a2_t", _d * 4), ("de_b_z", _d * 2), ("de_c_g", _d * 2), ("de_e_1", _d),
                ("de_e_0", _d), ("dq_order", _i), ("dq_tail", _d * Q_MAX), ("curvature_delay_steps", _i),
                ("est_on", _i), ("est_window", _i), ("est_every", _i), ("est_min", _i), ("est_max", _i),
                ("est_hysteresis", _i), ("est_age_none", _i)]


class Quant(ctypes.Structure):
    _fields_ = [("on", _i), ("clip", _i), ("scale", _d), ("offset", _d), ("lo", _d), ("hi", _d)]


class Run(ctypes.Structure):
    _fields_ = [("plant", Plant), ("ctrl", Ctrl), ("id", _i), ("rho", _p), ("fwd", _p), ("fwd_stride", _i),
                ("fwd_max", _i), ("back", _p), ("back_stride", _i), ("back_max", _i), ("measured_rho", _i),
                ("rho_delay", _p), ("rho_stride", _i), ("rho_max", _i), ("noise", _p), ("w", _p),
                ("states", _p), ("e_y", _p), ("steer", _p)]


def pack_lti4(model) -> Lti4:
    """A :class:`hil.model.DiscreteModel` (``a_d``, ``b_u_d``, ``b_rho_d``) as an :class:`Lti4`."""
    m = Lti4()
    m.a[:] = np.ascontiguousarray(model.a_d, dtype=float).ravel().tolist()
    m.b_u[:] = [float(v) for v in model.b_u_d]
    m.b_rho[:] = [float(v) for v in model.b_rho_d]
    return m


def pack_plant(plant, disturbed: bool) -> Plant:
    """A :class:`hil.model.DiscretePlant` as a :class:`Plant`: the rows of the matrix its ``step`` multiplies."""
    m = np.asarray(plant.step_matrix(disturbed), dtype=float)
    n = plant.n_states
    out = Plant()
    out.n, out.n_w = n, W_MAX if disturbed else 0
    a = np.zeros((NX_MAX, NX_MAX))
    a[:n, :n] = m[:n].T
    out.a[:] = a.ravel().tolist()
    out.b_u[:n] = m[n].tolist()
    out.b_rho[:n] = m[n + 1].tolist()
    for e in range(W_MAX if disturbed else 0):
        out.b_w[e][:n] = m[n + 2 + e].tolist()
    return out


def _pack_pid_part(c: Ctrl, pid, row: int) -> None:
    # The discrete coefficients exactly as the PidController computed and uses them (one row of a batch).
    c.kp, c.ki_dt, c.kd_gain = (float(np.ravel(g)[row]) for g in (pid.kp, pid.ki_dt, pid.kd_gain))
    c.d_pole = float(pid.d_pole)
    c.max_angle_rad = float(pid.limits.max_angle_rad)
    c.max_rate_rad_s = float(pid.limits.max_rate_rad_s)
    c.dt_s = float(pid.dt_s)


def _pack_q(c: Ctrl, b, a) -> None:
    order = len(a) - 1
    if not 1 <= order <= Q_MAX:
        raise SimulationError(f"kernel supports Q filters of order 1..{Q_MAX}, got {order}")
    c.q_order = order
    c.q_b[: order + 1] = [float(v) for v in b]
    c.q_a[: order + 1] = [float(v) for v in a]


def _pack_pid(c: Ctrl, ctrl, row: int, designs) -> None:
    _pack_pid_part(c, ctrl, row)


def _pack_cdob(c: Ctrl, ctrl, row: int, designs) -> None:
    _pack_pid_part(c, ctrl.feedback, row)
    c.model = pack_lti4(ctrl.model)
    _pack_q(c, ctrl.q_filter.b, ctrl.q_filter.a)


def _pack_delay(c: Ctrl, ctrl, row: int, delay_steps: int) -> None:
    c.delay_steps = int(delay_steps)
    c.max_delay_steps = int(ctrl.max_delay_steps)
    est = ctrl.delay_estimator
    if est is not None:
        s = est.spec
        c.est_on = 1
        c.est_window, c.est_every, c.est_min = s.window_steps, s.update_every_steps, s.min_samples
        c.est_max, c.est_hysteresis = s.max_steps, s.hysteresis_steps
        c.est_age_none = CMD_AGE_NONE  # the plant's "no age" code: no sample from there on
        if int(np.ravel(est.initial)[row]) != c.delay_steps:
            raise SimulationError("delay estimator and controller disagree on the initial delay")


def _pack_smith(c: Ctrl, ctrl, row: int, designs) -> None:
    _pack_pid_part(c, ctrl.feedback, row)
    c.model = pack_lti4(ctrl.model)
    _pack_delay(c, ctrl, row, int(np.ravel(ctrl.delay_steps)[row]))


def _pack_filtered(c: Ctrl, ctrl, row: int, designs: "Designs") -> None:
    """What fsp_pid and rcdob_pid share: PID, model, delay, lags, de-integrated model, the delay's filter."""
    from hil.control.lti import NormalizedLag
    from hil.control.robust_filter import DeintegratedModel

    _pack_pid_part(c, ctrl.feedback, row)
    c.model = pack_lti4(ctrl.model)
    d = designs.initial_delay(ctrl, row)  # the object's delay may change below (Designs)
    _pack_delay(c, ctrl, row, d)
    m = ctrl.spec.order
    if not 2 <= m <= LAG_MAX:
        raise SimulationError(f"kernel supports robust filter orders up to {LAG_MAX}, got {m}")
    c.lag_order, c.lag_gain = m, NormalizedLag(ctrl.alpha, m).gain
    co = DeintegratedModel(ctrl.model).coefficients
    c.de_a2_t[:] = np.ravel(co.a2_t).tolist()
    c.de_b_z[:], c.de_c_g[:] = co.b_z.tolist(), co.c_g.tolist()
    c.de_e_1, c.de_e_0 = co.e_1, co.e_0
    weights, p_bar = designs.design(ctrl, d)
    c.weights[:] = weights.tolist()
    c.p_bar, c.p_len = p_bar.ctypes.data, p_bar.size
    c.p_capacity = designs.capacity(ctrl) if ctrl.delay_estimator is not None else p_bar.size


def _pack_fsp(c: Ctrl, ctrl, row: int, designs) -> None:
    _pack_filtered(c, ctrl, row, designs)
    c.q_order = 1  # unused; keeps the record valid


def _pack_rcdob(c: Ctrl, ctrl, row: int, designs) -> None:
    _pack_filtered(c, ctrl, row, designs)
    b, a = ctrl.target  # the Q filter's coefficients: its Q Y and Q rho, and D_q of the AllPoles
    _pack_q(c, b, a)
    c.dq_order = len(a) - 1
    c.dq_tail[: len(a) - 1] = [float(v) for v in a[1:]]
    c.curvature_delay_steps = int(ctrl.curvature_delay_steps)


#: Controller name -> filler of :class:`Ctrl` from row ``row`` of the batched object the simulator built.
PACKERS: dict[str, Callable] = {
    "pid": _pack_pid,
    "cdob": _pack_cdob,
    "cdob_pid": _pack_cdob,
    "smith": _pack_smith,
    "fsp_pid": _pack_fsp,
    "rcdob_pid": _pack_rcdob,
}


class Designs:
    """The filters of the predictors' delays, from the objects' own :meth:`set_delay_steps`.

    :meth:`design` sets every row of the batched object ``ctrl`` to delay ``d`` and reads
    back its weights and FIR numerator (:class:`~hil.control.robust_filter.PredictorCoefficients`):
    the object's validation and its exact rational design (:mod:`hil.control.robust_filter`),
    cached per object and delay. The kernel's design callback (:attr:`callback`) serves a
    delay estimate's new delay the same way, mid-run. The objects are the kernel's own: they
    are not stepped, so changing their delay loses nothing.
    """

    def __init__(self) -> None:
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._initial: dict[int, tuple[object, np.ndarray]] = {}  # id -> (object kept alive, its rows' delays)
        self._run_ctrl: dict[int, object] = {}
        self.error: BaseException | None = None
        self.calls = 0  # designs the kernel asked for (estimate changes)
        self.seconds = 0.0  # time spent answering them
        self._fn = DESIGN_FN(self._design_into)

    def design(self, ctrl, d: int) -> tuple[np.ndarray, np.ndarray]:
        """``(weights, p_bar)`` of delay ``d`` as ``ctrl.set_delay_steps`` makes them (``p_bar`` unpadded)."""
        self.initial_delay(ctrl, 0)  # keep the rows' configured delays before the object changes
        key = (id(ctrl), int(d))
        if key not in self._cache:
            ctrl.set_delay_steps(np.full(ctrl.batch_shape, int(d), dtype=np.int64))
            p_bar = ctrl.p_bar
            self._cache[key] = (np.ascontiguousarray(np.reshape(ctrl.weights, (-1, 3))[0]),
                                np.ascontiguousarray(np.reshape(p_bar, (-1, p_bar.shape[-1]))[0]))
        return self._cache[key]

    def initial_delay(self, ctrl, row: int) -> int:
        """Row ``row``'s delay as the factory built the object."""
        if id(ctrl) not in self._initial:
            self._initial[id(ctrl)] = (ctrl, np.ravel(ctrl.delay_steps).copy())
        return int(self._initial[id(ctrl)][1][row])

    def capacity(self, ctrl) -> int:
        """The longest FIR numerator a new estimate can give: the longest delay's (``P~`` grows with ``d``)."""
        return self.design(ctrl, ctrl.max_delay_steps)[1].size

    def bind(self, run_id: int, ctrl) -> None:
        """The object that designs run ``run_id``'s filters."""
        self._run_ctrl[run_id] = ctrl

    @property
    def callback(self):
        """The ctypes design function of ``hil_kernel_run``."""
        return self._fn

    def _design_into(self, run_id, d, weights, p_bar, capacity) -> int:
        t0 = time.perf_counter()
        try:
            self.calls += 1
            w, p = self.design(self._run_ctrl[run_id], d)
            if p.size > capacity:
                raise SimulationError(f"a delay of {d} steps needs {p.size} filter taps, the kernel holds {capacity}")
            ctypes.memmove(weights, w.ctypes.data, 3 * 8)
            ctypes.memmove(p_bar, p.ctypes.data, p.size * 8)
            return p.size
        except BaseException as exc:  # noqa: BLE001 - raised by the caller once the C loop has returned
            self.error = self.error or exc
            return -1
        finally:
            self.seconds += time.perf_counter() - t0


def pack_controller(name: str, ctrl, row: int = 0, designs: Designs | None = None) -> Ctrl:
    """The :class:`Ctrl` record of row ``row`` of controller object ``ctrl`` (factory name ``name``)."""
    c = Ctrl()
    c.kind = KIND[name]
    c.q_order = 1
    PACKERS[name](c, ctrl, row, designs)
    return c


def pack_quantizer(q) -> Quant | None:
    """The :class:`Quant` of ``None`` (no quantization) or a :class:`UniformQuantizer`; ``None`` if neither."""
    out = Quant()
    if q is None:
        out.on = 0
        out.scale = 1.0
        return out
    if not isinstance(q, UniformQuantizer):
        return None
    out.on = 1
    out.clip = int(q.clip)
    out.scale, out.offset = float(q.scale), float(q.offset)
    out.lo = float(q.lo) if q.clip else -math.inf
    out.hi = float(q.hi) if q.clip else math.inf
    return out
