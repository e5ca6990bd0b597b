"""Precomputed results of the default design, so start-up does not import scipy to recompute them.

Two computations feed every default controller: the parameter-space gain
schedule for Table 1 and the default :class:`~hil.control.d_region.DesignSpec`
(:func:`hil.control.gains.design_schedule`: scipy.optimize, ~0.5 s with its
import), and the ZOH discretization of the Table 2 Q filter at the rig's 1 kHz
(:class:`hil.control.q_filter.QFilter`: scipy.signal, ~0.5 s to import). Their
results are kept here, keyed by *every* input they depend on, and used only
when the inputs match exactly; anything else is computed live. A test
(``tests/test_design_cache.py``) recomputes both live and checks these numbers
and keys, so the cache cannot drift from the design code.

Regenerate after a design change with ``python3 -m hil.control.design_cache``.
"""

from __future__ import annotations

__all__ = ["GAIN_SCHEDULES", "Q_FILTERS", "schedule_key", "q_filter_key"]


def schedule_key(params, spec) -> str:
    """Everything :func:`hil.control.gains.design_schedule` depends on, as text."""
    return f"{params!r}|{spec!r}"


def q_filter_key(spec, dt_s: float) -> str:
    """Everything the Q filter's discrete coefficients depend on, as text."""
    return f"{spec!r}|{float(dt_s)!r}"


#: schedule_key(TABLE1, DesignSpec()) -> GainSchedule.to_dict()
GAIN_SCHEDULES: dict[str, dict[str, list[float]]] = {
    "VehicleParams(c_f_n_per_rad=195000.0, c_r_n_per_rad=50000.0, l_f_m=1.3008, l_r_m=1.5453, mass_kg=1997.6, "
    "i_z_kg_m2=3728.0, preview_gain_s=0.5)|DesignSpec(region=DStabilityRegion(sigma_min_rad_s=2.5, zeta_min=0.7, "
    "omega_n_max_rad_s=150.0), crossover_rad_s=85.0, derivative_filter_rad_s=1000.0, speeds_mps=(5.0, 7.5, 10.0, "
    "12.5, 15.0, 17.5, 20.0), design_speed_mps=10.0, interior_margin=0.02, relaxation_scales=(1.0, 0.9, 0.8, 0.7, "
    "0.6, 0.5, 0.4))": {
        "speeds_mps": [5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0],
        "kp": [2.2387762648047653, 2.1324098575650114, 1.3192205441610567, 1.1488887594390054, 0.9403842323315521,
               0.7415270017998492, 0.6461966288687795],
        "ki": [4.403606696030627, 6.2316019460505725, 2.857096754494932, 1.5821359055974675, 1.2025525722943338,
               0.9540732702555056, 0.8851949963349657],
        "kd": [0.31749699189162783, 0.24095016852015125, 0.19414326716395452, 0.16256369638566628,
               0.13982035413996538, 0.12265974226786967, 0.10925100691056222],
        "sigma_scale": [0.5, 0.7, 1.0, 0.9, 0.9, 0.8, 0.7],
    },
}

#: q_filter_key(TABLE2, dt) -> (b, a) of QFilter (unity DC gain)
Q_FILTERS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "ButterworthSpec(passband_rad_s=1000.0, stopband_rad_s=10000.0, passband_atten_db=3.0, stopband_atten_db=30.0, "
    "cutoff_from_unrounded_order=True)|0.001": (
        (0.0, 0.30554888439216366, 0.1888742865761754),
        (1.0, -0.7481497781981392, 0.2425729491664782),
    ),
}


def _live() -> tuple[dict, dict]:
    """The entries above, computed live (imports scipy)."""
    from hil.control.d_region import DesignSpec
    from hil.control.gains import design_schedule
    from hil.control.q_filter import TABLE2, discretize_q
    from hil.model import TABLE1

    schedules = {schedule_key(TABLE1, DesignSpec()): design_schedule(TABLE1, DesignSpec()).to_dict()}
    b, a = discretize_q(TABLE2, 1e-3)
    filters = {q_filter_key(TABLE2, 1e-3): (tuple(float(v) for v in b), tuple(float(v) for v in a))}
    return schedules, filters


if __name__ == "__main__":  # pragma: no cover - prints the two tables to paste above
    import pprint

    s, f = _live()
    pprint.pprint({"GAIN_SCHEDULES": s, "Q_FILTERS": f}, width=118)
