"""The map's combination weight λ (eq. C, ``core/map_combine.py``) against a sample-by-sample
loop written from the formula, and the same however the queue is flushed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift_observer.core.map_combine import COMBINE_WINDOW, CombineWeight

A = 0.85
B = 32


def blocks(seed: int, count: int = 400) -> list[dict[str, object]]:
    """Random blocks: the samples' steps and (e_o, δ), the map's move, a start now and then;
    δ carries some of e_o (the map has some share)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        n = B if rng.random() > 0.1 else int(rng.integers(1, B))
        full = rng.random() < 0.3
        sel = np.arange(n) if full else np.flatnonzero(rng.random(n) < 0.4)
        eo = rng.normal(0.0, 2.0, sel.size)
        delta = 0.3 * eo + rng.normal(0.0, 1.0, sel.size)
        out.append({"n": n, "sel": sel, "full": full and sel.size == n,
                    "pair": np.column_stack([eo, delta]), "moved": float(rng.normal(0.0, 0.2)),
                    "start": k == 0 or rng.random() < 0.02})
    return out


def reference(bl: list[dict[str, object]], warmup: int) -> list[float]:
    """λ after each block with samples, one sample at a time (module docstring of
    map_combine: differences to the previous sample, block-cluster scores, James-Stein)."""
    prev = None  # (step, e_o, δ) of the previous sample; None: the chain starts
    ca = cb = cc = 0.0
    seen = 0
    lam = 0.0
    out = []
    pos = 0
    for b in bl:
        base, n = pos, int(b["n"])  # type: ignore[call-overload]
        pos += n
        if b["start"]:
            prev = None
        sel, pair = b["sel"], b["pair"]
        assert isinstance(sel, np.ndarray) and isinstance(pair, np.ndarray)
        if sel.size == 0:
            continue
        ed = dd = 0.0
        for i in range(sel.size):
            step, e, d = base + int(sel[i]), float(pair[i, 0]), float(pair[i, 1])
            if prev is None:
                et, dt = e, d
            else:
                w = A ** (step - prev[0])
                pd = prev[2] + (float(b["moved"]) if i == 0 else 0.0)  # type: ignore[arg-type]
                et, dt = e - w * prev[1], d - w * pd
            ed += et * dt
            dd += dt * dt
            prev = (step, e, d)
        seen += sel.size
        if seen > warmup:
            beta = (1.0 - 1.0 / COMBINE_WINDOW) ** sel.size
            ca, cb = beta * ca + ed, beta * cb + dd
            u = ed - ca / cb * dd
            cc = beta * cc + u * u
            lh = ca / cb
            lam = 0.0 if lh <= 0.0 else min(max(lh - cc / (cb * cb * lh), 0.0), 1.0)
        out.append(lam)
    return out


def run(bl: list[dict[str, object]], warmup: int, flush_every: int) -> list[float]:
    cw = CombineWeight(B)
    cw.set_pole(A)
    cw.warmup = warmup
    out: list[float] = []
    for k, b in enumerate(bl):
        base = cw.steps
        cw.steps += int(b["n"])  # type: ignore[call-overload]
        if b["start"]:
            cw.start()
        sel, pair = b["sel"], b["pair"]
        assert isinstance(sel, np.ndarray) and isinstance(pair, np.ndarray)
        if sel.size:
            cw.queue(pair.copy(), None if b["full"] else sel, base, float(b["moved"]))  # type: ignore[arg-type]
        if (k + 1) % flush_every == 0:
            out += cw.flush()
    return out + cw.flush()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lambda_is_the_sample_by_sample_formula(seed: int) -> None:
    bl = blocks(seed)
    want = reference(bl, warmup=300)
    assert 0.05 < want[-1] < 0.95  # the map has a share here, neither none nor all
    for every in (1, 7, len(bl)):
        got = run(bl, warmup=300, flush_every=every)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    # one at a time (the node) and all at once (replay) give the same numbers, bit for bit
    assert run(bl, 300, 1) == run(bl, 300, len(bl))


def test_a_global_drift_gives_no_share() -> None:
    """δ unrelated to e_o (the map only adds its noise): λ stays near 0."""
    rng = np.random.default_rng(9)
    bl = blocks(3)
    for b in bl:
        pair = b["pair"]
        assert isinstance(pair, np.ndarray)
        pair[:, 1] = rng.normal(0.0, 1.0, pair.shape[0])
    got = run(bl, warmup=0, flush_every=5)
    assert max(got[len(got) // 2:]) < 0.1
    assert got == pytest.approx(reference(bl, warmup=0), rel=1e-9, abs=1e-12)
    assert all(math.isfinite(v) for v in got)
