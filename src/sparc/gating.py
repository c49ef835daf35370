"""Where a coupled forecast should fall back to the vehicle-free one: the gate distances chosen
on held-out errors (:class:`sparc.coupled.CoupledPredictor` applies them). numpy only, so the
studies check a gate rule without loading PyTorch."""

from __future__ import annotations

import numpy as np

from sparc._validation import check_choice
from sparc.errors import ConfigError, ShapeError

__all__ = ["GATE_RULES", "choose_gates"]

#: How a gate distance is admitted (:func:`choose_gates`).
GATE_RULES = ("pooled", "every_set")


def choose_gates(sse, counts, gates, *, rule: str = "pooled") -> dict:
    """The fallback distance ``d_star_j`` per horizon from held-out errors of ``T`` held-out sets.

    ``sse: (T, G, k)`` summed squared displacement errors of candidate ``gates: (G,)`` (m; ``0``
    = the vehicle-free model) on held-out set ``t`` of ``counts[t]`` samples
    (:meth:`CoupledPredictor.gate_errors`). ``d_star_j`` is the admissible candidate of least
    pooled MSE ``sum_t sse_t / sum_t counts_t``, ties to the smaller distance. ``rule="pooled"``:
    every candidate is admissible; ``"every_set"``: only those whose MSE is no larger than the
    vehicle-free model's on every held-out set (``0`` always is).
    Returns ``{"d_star": [k], "held_out_mse": {gate: [k]}, "admissible": {gate: [k]}}``.
    """
    check_choice(rule, "gate rule", GATE_RULES)
    sse, counts, gates = np.asarray(sse, float), np.asarray(counts, float), [float(g) for g in gates]
    if sse.ndim != 3 or sse.shape[:2] != (len(counts), len(gates)):
        raise ShapeError(f"sse must have shape (T, G, k) = ({len(counts)}, {len(gates)}, k); got {sse.shape}")
    if 0.0 not in gates:
        raise ConfigError(f"gates must include 0 (the vehicle-free model); got {gates}")
    zero = gates.index(0.0)
    mse_t = sse / counts[:, None, None]
    admissible = np.all(mse_t <= mse_t[:, zero:zero + 1] * (1 + 1e-12), axis=0)  # (G, k)
    if rule == "pooled":
        admissible[:] = True
    pooled = sse.sum(axis=0) / counts.sum()
    order = np.argsort(gates, kind="stable")
    best = []
    for j in range(sse.shape[2]):
        cand = [g for g in order if admissible[g, j]]
        best.append(gates[min(cand, key=lambda g: (pooled[g, j], gates[g]))])
    return {"d_star": best, "rule": rule, "held_out_mse": {g: pooled[i].tolist() for i, g in enumerate(gates)},
            "held_out_mse_per_set": mse_t.tolist()}
