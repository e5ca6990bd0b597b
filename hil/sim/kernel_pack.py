"""The kernel's parameter records (mirrors of the C structs in ``_kernel.c``) filled from the Python objects.

Every number the kernel uses is read from the very objects the simulator and
the ECU process step (:func:`hil.control.factory.make_controller`,
:meth:`hil.model.PathTrackingModel.discretize`, the quantizers): no gain,
filter coefficient or matrix is derived a second time here.

Adding a controller to the kernel: write ``_pack_<name>`` filling
:class:`Ctrl` from the object, list it in :data:`PACKERS`, and add its step to
``ctrl_update`` in ``_kernel.c``. Adding a plant input: a column of
:class:`Lti4`'s ``b_extra`` and a per-step profile in :class:`Run`'s ``extra``.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable

import numpy as np

from hil.errors import SimulationError
from hil.quantize import UniformQuantizer

__all__ = ["Lti4", "Ctrl", "Quant", "Run", "PACKERS", "pack_lti4", "pack_controller", "pack_quantizer", "KIND"]

Q_MAX = 8
EXTRA_MAX = 4
_d = ctypes.c_double
_i = ctypes.c_int64
_p = ctypes.c_void_p

#: Controller kinds (the C enum).
KIND = {"pid": 0, "cdob": 1, "cdob_pid": 2, "smith": 3}


class Lti4(ctypes.Structure):
    _fields_ = [("a", _d * 16), ("b_u", _d * 4), ("b_rho", _d * 4), ("b_extra", (_d * 4) * EXTRA_MAX),
                ("n_extra", _i)]


class Ctrl(ctypes.Structure):
    _fields_ = [("kind", _i), ("kp", _d), ("ki_dt", _d), ("kd_gain", _d), ("d_pole", _d),
                ("max_angle_rad", _d), ("max_rate_rad_s", _d), ("dt_s", _d), ("model", Lti4),
                ("q_order", _i), ("q_b", _d * (Q_MAX + 1)), ("q_a", _d * (Q_MAX + 1)), ("smith_steps", _i)]


class Quant(ctypes.Structure):
    _fields_ = [("on", _i), ("clip", _i), ("scale", _d), ("offset", _d), ("lo", _d), ("hi", _d)]


class Run(ctypes.Structure):
    _fields_ = [("plant", Lti4), ("ctrl", Ctrl), ("rho", _p), ("fwd", _p), ("fwd_stride", _i), ("fwd_max", _i),
                ("back", _p), ("back_stride", _i), ("back_max", _i), ("measured_rho", _i), ("rho_delay", _p),
                ("rho_stride", _i), ("rho_max", _i), ("noise", _p),
                ("noise_stride", _i), ("extra", _p * EXTRA_MAX), ("extra_stride", _i * EXTRA_MAX),
                ("states", _p), ("steer", _p)]


def pack_lti4(model) -> Lti4:
    """A :class:`hil.model.DiscreteModel` (``a_d``, ``b_u_d``, ``b_rho_d``) as an :class:`Lti4`."""
    m = Lti4()
    m.a[:] = np.ascontiguousarray(model.a_d, dtype=float).ravel().tolist()
    m.b_u[:] = [float(v) for v in model.b_u_d]
    m.b_rho[:] = [float(v) for v in model.b_rho_d]
    m.n_extra = 0
    return m


def _pack_pid_part(c: Ctrl, pid) -> None:
    # The discrete coefficients exactly as the PidController computed and uses them.
    c.kp = float(pid.kp)
    c.ki_dt = float(pid._ki_dt)
    c.kd_gain = float(pid._kd_gain)
    c.d_pole = float(pid._d_pole)
    c.max_angle_rad = float(pid.limits.max_angle_rad)
    c.max_rate_rad_s = float(pid.limits.max_rate_rad_s)
    c.dt_s = float(pid.dt_s)


def _pack_pid(c: Ctrl, ctrl) -> None:
    _pack_pid_part(c, ctrl)


def _pack_cdob(c: Ctrl, ctrl) -> None:
    _pack_pid_part(c, ctrl.feedback)
    c.model = pack_lti4(ctrl.model)
    q = ctrl.q_filter
    if not 1 <= q.order <= Q_MAX:
        raise SimulationError(f"kernel supports Q filters of order 1..{Q_MAX}, got {q.order}")
    c.q_order = q.order
    c.q_b[: q.order + 1] = [float(v) for v in q.b]
    c.q_a[: q.order + 1] = [float(v) for v in q.a]


def _pack_smith(c: Ctrl, ctrl) -> None:
    _pack_pid_part(c, ctrl.feedback)
    c.model = pack_lti4(ctrl.model)
    c.smith_steps = int(np.asarray(ctrl.delay_steps).reshape(-1)[0]) if np.size(ctrl.delay_steps) else 0
    c.q_order = 1  # unused; keeps the record valid


#: Controller name -> filler of :class:`Ctrl` from the object :func:`make_controller` built (batch shape ``()``).
PACKERS: dict[str, Callable[[Ctrl, object], None]] = {
    "pid": _pack_pid,
    "cdob": _pack_cdob,
    "cdob_pid": _pack_cdob,
    "smith": _pack_smith,
}


def pack_controller(name: str, ctrl) -> Ctrl:
    """The :class:`Ctrl` record of controller object ``ctrl`` (factory name ``name``)."""
    c = Ctrl()
    c.kind = KIND[name]
    c.q_order = 1
    PACKERS[name](c, ctrl)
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
