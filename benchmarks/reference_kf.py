"""Reference filters of the real-trace benches (issue 25 §1, §4), independent of the package.

Owns two plain Kalman filters written from the equations, not from ``drift_observer``:

* :func:`per_sample` — the exact per-sample filter of DESIGN §12. State ``[θ, x_f]``. Between
  events (sensor samples and grid times) it predicts with the exact lag ``e = e^{-h/T}``:
  ``F = [[1, 0], [1-e, e]]``, input ``(1-e)·u`` with ``u = m[k-d]`` held over
  ``((k-1)·P, k·P]``, process noise ``Q = diag(ρ·h/P, 0)`` (σv² = 1); it updates at each
  sample at its own time with ``H = [0, 1]`` and the time-varying Riccati gain (paper eq. 5-6
  with the interval's transition). It knows the true a and delay. Its estimate for the model
  value at ``t_k`` is ``m_k + θ̂`` after every sample stamped ≤ ``t_k``. It runs a vector of
  noise ratios at once; :func:`best_per_sample` picks the one of least RMSE against the truth
  (a 1-D search, coarse decades then a fine grid: a reference may cheat).
* :func:`joint_map` — a joint Kalman filter over ``[θ, map nodes, x_f]`` on the grid: the drift
  the sensor sees at step k is ``θ + w(op_{k-d})·N`` (bilinear weights ``w``), θ and every node
  a random walk; its map estimate is ``m_k + θ̂ + w(op_k)·N̂`` after the update of step k.
  :func:`best_joint_map` searches the two noise variances (a coordinate search).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

P0 = 1e6  # prior variance of θ and x_f, in units of σv² (vague)


def per_sample(model: FloatArray, t_ns: IntArray, y: FloatArray, *, a: float, d: int,
               period_ns: int, rho: FloatArray) -> FloatArray:
    """Estimates ``m_k + θ̂`` at each grid step, one column per noise ratio in ``rho``."""
    n, m_cnt = model.size, rho.size
    tc = -period_ns / np.log(a)  # T in ns
    u = np.concatenate((np.full(d, model[0]), model[: n - d]))
    th, x = np.zeros(m_cnt), np.full(m_cnt, model[0])
    p11, p12, p22 = np.full(m_cnt, P0), np.zeros(m_cnt), np.full(m_cnt, P0)
    out = np.empty((n, m_cnt))
    out[0] = model[0]
    k_of = -(-t_ns // period_ns)
    j, ns = 0, t_ns.size
    while j < ns and k_of[j] == 0:  # samples at t = 0: update the prior
        th, x, p11, p12, p22 = _update(th, x, p11, p12, p22, float(y[j]))
        j += 1
    out[0] = model[0] + th
    for k in range(1, n):
        t_prev = (k - 1) * period_ns
        while j < ns and k_of[j] == k:
            h = int(t_ns[j]) - t_prev
            th, x, p11, p12, p22 = _predict(th, x, p11, p12, p22, float(u[k]),
                                            np.exp(-h / tc), rho * (h / period_ns))
            th, x, p11, p12, p22 = _update(th, x, p11, p12, p22, float(y[j]))
            t_prev = int(t_ns[j])
            j += 1
        h = k * period_ns - t_prev
        if h > 0:
            th, x, p11, p12, p22 = _predict(th, x, p11, p12, p22, float(u[k]),
                                            np.exp(-h / tc), rho * (h / period_ns))
        out[k] = model[k] + th
    return out


State = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


def _predict(th: FloatArray, x: FloatArray, p11: FloatArray, p12: FloatArray, p22: FloatArray,
             u: float, e: float, q: FloatArray) -> State:
    """``x ← F x + B u``, ``P ← F P Fᵀ + Q`` over one interval (module docstring)."""
    g = 1.0 - e
    x_new = e * x + g * (u + th)
    n22 = g * g * p11 + 2.0 * g * e * p12 + e * e * p22
    n12 = g * p11 + e * p12
    return th, x_new, p11 + q, n12, n22


def _update(th: FloatArray, x: FloatArray, p11: FloatArray, p12: FloatArray, p22: FloatArray,
            y: float) -> State:
    """Measurement update with ``H = [0, 1]``, σv² = 1."""
    s = p22 + 1.0
    k1, k2 = p12 / s, p22 / s
    innov = y - x
    return (th + k1 * innov, x + k2 * innov, p11 - k1 * p12, p12 * (1.0 - k2),
            p22 * (1.0 - k2))


def rmse_columns(est: FloatArray, truth: FloatArray, k0: int) -> FloatArray:
    """RMSE of each column of ``est`` against ``truth`` from step ``k0`` on."""
    err = est[k0:] - truth[k0:, None]
    out: FloatArray = np.sqrt(np.mean(err ** 2, axis=0))
    return out


def best_per_sample(model: FloatArray, truth: FloatArray, t_ns: IntArray, y: FloatArray, *,
                    a: float, d: int, period_ns: int, k0: int) -> tuple[float, float]:
    """``(rho, rmse)`` of the per-sample filter at its best noise ratio (decades, then 1/8)."""
    coarse = 10.0 ** np.arange(-9.0, 1.0)
    r = rmse_columns(per_sample(model, t_ns, y, a=a, d=d, period_ns=period_ns, rho=coarse),
                     truth, k0)
    centre = np.log10(coarse[int(np.argmin(r))])
    fine = 10.0 ** (centre + np.arange(-8, 9) / 8.0)
    rf = rmse_columns(per_sample(model, t_ns, y, a=a, d=d, period_ns=period_ns, rho=fine),
                      truth, k0)
    i = int(np.argmin(rf))
    return float(fine[i]), float(rf[i])


def joint_map(model: FloatArray, y_grid: FloatArray, weights: FloatArray, *, a: float, d: int,
              q_theta: float, q_node: float, node_prior: float, r: float) -> FloatArray:
    """Map estimates ``m_k + θ̂ + w_k·N̂`` of the joint filter (module docstring).

    ``y_grid``: the sensor on the grid (NaN: no sample at that step). Variances in ppm²
    (``r`` = σv², the node prior, θ's and each node's random-walk variance per step).
    """
    n, g = weights.shape
    dim = g + 2  # θ, nodes, x_f
    u = np.concatenate((np.full(d, model[0]), model[: n - d]))
    wd = np.concatenate((np.repeat(weights[:1], d, axis=0), weights[: n - d]))
    z = np.zeros(dim)
    z[-1] = model[0]
    p = np.diag(np.concatenate(([P0 * r], np.full(g, node_prior), [P0 * r])))
    qd = np.concatenate(([q_theta], np.full(g, q_node), [0.0]))
    out = np.empty(n)
    row = np.zeros(dim)
    for k in range(n):
        if k:
            row[0], row[1:-1], row[-1] = 1.0 - a, (1.0 - a) * wd[k], a
            z[-1] = row @ z + (1.0 - a) * u[k]
            fp = row @ p
            p[-1, :] = fp
            p[:, -1] = fp
            p[-1, -1] = fp @ row
            p[np.diag_indices(dim)] += qd
        yk = y_grid[k]
        if np.isfinite(yk):
            pc = p[:, -1].copy()
            gain = pc / (pc[-1] + r)
            z += gain * (yk - z[-1])
            p -= np.outer(gain, pc)
        out[k] = model[k] + z[0] + weights[k] @ z[1:-1]
    return out


def best_joint_map(model: FloatArray, truth: FloatArray, y_grid: FloatArray,
                   weights: FloatArray, *, a: float, d: int, k0: int, node_prior: float,
                   r: float, q_theta0: float) -> tuple[float, float, float]:
    """``(q_theta, q_node, rmse)`` of the joint filter at its best variances (ppm² per step).

    A coordinate search from ``q_theta0`` (the per-sample reference's ρ·σv²): ``q_node`` over
    decades 1e-7..1e-2 (and 0 with no node prior: the filter without a map, which is the
    per-sample filter on the grid), then ``q_theta`` over 0.1..10 times the start.
    """
    def run(q_theta: float, q_node: float, prior: float) -> float:
        est = joint_map(model, y_grid, weights, a=a, d=d, q_theta=q_theta, q_node=q_node,
                        node_prior=prior, r=r)
        return float(np.sqrt(np.mean((est[k0:] - truth[k0:]) ** 2)))

    best = (q_theta0, 0.0, run(q_theta0, 0.0, 0.0))
    for q_node in 10.0 ** np.arange(-7.0, -1.0):
        got = run(q_theta0, float(q_node), node_prior)
        if got < best[2]:
            best = (q_theta0, float(q_node), got)
    prior = node_prior if best[1] > 0.0 else 0.0
    for f in (0.1, 0.3, 3.0, 10.0):
        got = run(q_theta0 * f, best[1], prior)
        if got < best[2]:
            best = (q_theta0 * f, best[1], got)
    return best
