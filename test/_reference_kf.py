"""An independent per-sample Kalman filter of the paper's model (plain numpy, none of the
package's code): the reference the package's per-sample filter (DESIGN §12) is tested against.

State ``[theta, x_f]``; between events ``h`` apart the lag ``T = -period / ln a`` is exact with
the delayed model ``u_k = m_{k-d}`` held over the step's interval ``((k-1) period, k period]``;
``theta`` is a random walk of variance ``rho h / period`` (sigma_v^2 = 1). A sample updates
with ``H = [0, 1]``, ``R = 1``. ``P`` starts at the fixed point of the one-period Riccati
recursion (found here by iterating it), plus ``p0_extra`` on theta's variance (the start
value's own uncertainty), the state at ``[theta0, s0]`` (DESIGN §3).
"""

from __future__ import annotations

import numpy as np


def steady_posterior(a: float, rho: float) -> np.ndarray:
    """The posterior ``P`` of the one-period Riccati recursion at its fixed point (iterated)."""
    F = np.array([[1.0, 0.0], [1.0 - a, a]])
    Q = np.diag([rho, 0.0])
    H = np.array([[0.0, 1.0]])
    P = np.eye(2)
    for _ in range(100_000):
        Pm = F @ P @ F.T + Q
        K = Pm @ H.T / (H @ Pm @ H.T + 1.0)
        new = (np.eye(2) - K @ H) @ Pm
        if np.allclose(new, P, rtol=1e-15, atol=0.0):
            return new
        P = new
    return P


def reference_filter(step_t: np.ndarray, model: np.ndarray, sample_t: np.ndarray,
                     sample_v: np.ndarray, a: float, rho: float, delay: int, period: int,
                     theta0: float = 0.0, trace: list | None = None,
                     p0_extra: float = 0.0) -> np.ndarray:
    """theta-hat at every step ``step_t`` (ns, consecutive grid times) of model ``model``,
    from the samples ``(sample_t, sample_v)`` (ns, sorted) at their own times. ``trace``:
    appended per step with None (P at the steady state and one sample on the grid time) or
    ``(e / sqrt(S) of each update, P[0, 0] after the step)``; P within 1e-12 (relative) of
    the steady state is set to it."""
    P_ss = steady_posterior(a, rho)
    T = -period / np.log(a)
    H = np.array([0.0, 1.0])
    P = steady_posterior(a, rho) + np.diag([p0_extra, 0.0])
    hist = [float(model[0])] * (delay + 1)
    out = np.empty(step_t.size)
    first = sample_v[(sample_t > step_t[0] - period) & (sample_t <= step_t[0])]
    x = np.array([theta0, first[0] if first.size else model[0] + theta0])

    def predict(x: np.ndarray, P: np.ndarray, h: float, u: float) -> tuple:
        phi = np.exp(-h / T)
        F = np.array([[1.0, 0.0], [1.0 - phi, phi]])
        Q = np.diag([rho * h / period, 0.0])
        return F @ x + np.array([0.0, (1.0 - phi) * u]), F @ P @ F.T + Q

    for k, (tk, mk) in enumerate(zip(step_t.tolist(), model.tolist())):
        hist = [*hist[1:], mk]
        u = hist[0]
        t = tk - period
        mine = (sample_t > tk - period) & (sample_t <= tk)
        steady = bool((P_ss == P).all()) and list(sample_t[mine]) == [tk]
        zs = []
        for ts, y in zip(sample_t[mine].tolist(), sample_v[mine].tolist()):
            x, P = predict(x, P, ts - t, u)
            S = H @ P @ H + 1.0
            zs.append(float((y - H @ x) / np.sqrt(S)))
            K = P @ H / S
            x = x + K * (y - H @ x)
            P = P - np.outer(K, K) * S
            t = ts
        x, P = predict(x, P, tk - t, u)
        if np.all(np.abs(P - P_ss) <= 1e-12 * np.abs(P_ss)):
            P = P_ss.copy()
        if trace is not None:
            trace.append(None if steady else (tuple(zs), float(P[0, 0])))
        out[k] = x[0]
    return out
