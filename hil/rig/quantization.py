"""How far the bus's quantization can move a run: :func:`quantization_bound_m`.

A lockstep run equals the simulator with the DBC quantizers of ``E_Y`` and
``DELTA_F`` (:mod:`hil.rig.lockstep`); against the *unquantized* simulation
the difference is the closed loop's response to the quantization errors,
bounded here from the loop's impulse responses.
"""

from __future__ import annotations

import numpy as np
from cantools.database.can import Database

from hil.can.codec import dbc_quantizer, load_dbc
from hil.errors import SimulationError

__all__ = ["quantization_bound_m"]


def quantization_bound_m(scenario, *, path=None, n_steps: int | None = None, db: Database | None = None) -> float:
    """Bound on ``max_k |e_y(bus) - e_y(no bus)|`` from the DBC quantization of ``E_Y`` and ``DELTA_F``.

    While the steering limits are inactive the closed loop is linear and
    time-invariant, so the difference between the quantized and the
    unquantized run is the loop's response to the quantization errors,
    ``n_y[k] = Q_y(y[k]) - y[k]`` (``|n_y| <= q_y / 2``) entering at the
    measurement and ``n_u[k]`` (``|n_u| <= q_u / 2``) at the command:
    ``de_y[k] = sum_j h_y[j] n_y[k-j] + h_u[j] n_u[k-j]``, hence

        max |de_y| <= q_y / 2 * sum |h_y| + q_u / 2 * sum |h_u|,

    with ``h_y``, ``h_u`` the closed loop's impulse responses from the two
    entry points to ``e_y``. They are measured here with the offline
    simulator itself: an impulse of 1e-6 through the quantizer hooks,
    differenced against the unperturbed run, over the run's length. The
    impulse goes in at step 1, not 0: the PID's first step initializes its
    derivative from its first input, so step 0 is the one step at which the
    loop is not time-invariant.

    The bound needs the loop to stay linear: one ``E_Y`` step (1e-6 m) kicks
    the PID's filtered derivative by ``k_d q_y / (tau + dt)`` (0.1 mrad in
    1 ms at 10 m/s, i.e. 0.1 rad/s), below the default 1 rad/s rate limit; a
    run that hits a steering limit anywhere is refused.

    Raises
    ------
    SimulationError
        If the steering limits are active anywhere in the run (the loop is
        not linear and the bound does not hold).
    """
    from hil.sim.closed_loop import simulate
    from hil.sim.scenario_run import run_spec

    path = scenario.build_path() if path is None else path
    spec = run_spec(scenario, path)
    db = load_dbc() if db is None else db
    eps, k_in = 1e-6, 1
    calls = {"meas": 0, "cmd": 0}

    def impulse(row: int, which: str):
        def hook(v):
            v = np.array(v, dtype=float)
            if calls[which] == k_in:
                v[row] += eps
            calls[which] += 1
            return v

        return hook

    res = simulate(
        [spec, spec, spec],
        config=scenario.controller_config(),
        settle_s=scenario.settle_s,
        measurement_quantizer=impulse(1, "meas"),
        command_quantizer=impulse(2, "cmd"),
    )
    n = res.e_y_m.shape[1] if n_steps is None else min(int(n_steps), res.e_y_m.shape[1])
    # The bound needs the limits inactive in the quantized run (the one with the larger kicks).
    quantized = simulate(
        [spec],
        config=scenario.controller_config(),
        settle_s=scenario.settle_s,
        measurement_quantizer=dbc_quantizer("TRACKING_STATE", "E_Y", db=db),
        command_quantizer=dbc_quantizer("STEERING_CMD", "DELTA_F", db=db),
    )
    limits = scenario.limits
    for u in (res.steer_rad[0, :n], quantized.steer_rad[0, :n]):
        rate = np.abs(np.diff(u)) / scenario.dt_s
        at_rate_limit = rate.size and rate.max() >= 0.99 * limits.max_rate_rad_s
        if np.max(np.abs(u)) >= 0.99 * limits.max_angle_rad or at_rate_limit:
            raise SimulationError(
                "the steering limits are active: the loop is not linear and the quantization bound does not hold"
            )
    h_y = (res.e_y_m[1, k_in:n] - res.e_y_m[0, k_in:n]) / eps
    h_u = (res.e_y_m[2, k_in:n] - res.e_y_m[0, k_in:n]) / eps
    q_y = abs(db.get_message_by_name("TRACKING_STATE").get_signal_by_name("E_Y").scale)
    q_u = abs(db.get_message_by_name("STEERING_CMD").get_signal_by_name("DELTA_F").scale)
    return float(q_y / 2 * np.abs(h_y).sum() + q_u / 2 * np.abs(h_u).sum())
