"""The QP solvers against Clarabel on the normalised problem (issue 24, item 4): no feasible QP
called infeasible, no violating answer called feasible, whatever the rows' scale and ``|u_ref|``.

Every constraint ``a_k u >= b_k`` of an instance is divided by ``||a_k||`` before Clarabel sees it,
so its slack is a distance. A wrong infeasible flag: a solver says infeasible where Clarabel finds
a point of the box with slack ``>= 1e-6`` on every normalised row (:func:`oracle.clarabel_margin`).
A wrong feasible one: a solver's ``u`` misses a normalised row, or the box, beyond rounding
(``1e-9`` of the sizes, as :func:`sparc.safety.verified`), or Clarabel proves the QP infeasible.
"""

import numpy as np
import pytest

from oracle import clarabel_margin, clarabel_qp
from sparc.regions import BoxRegion
from sparc.safety import BarrierValue, SafetyFilter, solve_cbf_qp, solve_qp_daqp
from sparc.systems import FunctionalSystem

KINDS = ("feasible", "tight", "degenerate", "infeasible")
#: the shapes swept: one input with several constraints and one constraint on several inputs
#: (the exact solver and daqp), several of each (daqp)
SHAPES = [(1, 1), (1, 2), (1, 3), (2, 1), (3, 1), (2, 2), (2, 3), (3, 2), (3, 3)]
BATCH = 96  # instances per box, a quarter of each kind
BOXES = 2


def _instances(rng, m, k, n):
    """``n`` instances ``(u_ref, A, b, lower, upper, kind)`` on one random box, a quarter of each kind:

    * feasible: every row ``margin >= 10**-5.5`` (normalised) beyond a point ``t`` of the box;
    * tight: row 0 met only at the box corner that maximises it (``b = a . corner``), or every
      row met with equality at ``t``, the optimum of ``u_ref = t - A^T lambda``, ``lambda >= 0``;
    * degenerate: a zero row (``b`` of either sign or zero), a row with a zero entry, a duplicate
      row, a parallel one (the same half-space or a slab of width 0, 1e-3 or 0.5 with the other);
    * infeasible: a row ``>= 1e-3`` beyond the corner that maximises it, or two opposite rows
      ``>= 1e-3`` apart.

    Rows unit before each is scaled by ``10**U(-8, 8)`` (``b`` with it); ``|u_ref|`` up to 1e8, a
    fifth of them ``+-1e8`` in every coordinate (the issue's instance).
    """
    lower, upper = -rng.uniform(0.1, 3.0, m), rng.uniform(0.1, 3.0, m)
    kind = rng.permutation(np.arange(n) % 4)
    A = rng.normal(size=(n, k, m))
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    t = rng.uniform(lower, upper, (n, m))
    b = np.einsum("nkm,nm->nk", A, t) - 10.0 ** rng.uniform(-5.5, 0.0, (n, k))
    u_ref = t + rng.normal(size=(n, m)) * 10.0 ** rng.uniform(-1, 8, (n, 1))
    huge = rng.random(n) < 0.2
    u_ref[huge] = rng.choice([-1e8, 1e8], (huge.sum(), m))
    for i in range(n):
        a, corner = A[i], np.where(A[i, 0] > 0, upper, lower)
        if kind[i] == 1 and rng.random() < 0.5:
            b[i, 0] = a[0] @ corner
            b[i, 1:] = a[1:] @ corner - 10.0 ** rng.uniform(-5.5, 0.0, k - 1)
        elif kind[i] == 1:
            b[i] = a @ t[i]
            u_ref[i] = t[i] - a.T @ rng.uniform(0, 1, k) * 10.0 ** rng.uniform(-1, 8)
        elif kind[i] == 2:
            choice = rng.integers(0, 4 if k > 1 else 2)
            if choice == 0:
                j = rng.integers(k)
                a[j], b[i, j] = 0.0, rng.choice([0.0, -1.0, 1e-3])
            elif choice == 1:
                a[rng.integers(k), rng.integers(m)] = 0.0
            elif choice == 2:
                a[1], b[i, 1] = a[0], b[i, 0]
            elif rng.random() < 0.5:
                a[1], b[i, 1] = a[0], b[i, 0] + rng.choice([0.0, 1e-3, -1e-3])
            else:
                b[i, 0] = a[0] @ t[i]
                a[1], b[i, 1] = -a[0], -b[i, 0] - rng.choice([0.0, 1e-3, 0.5])
        elif kind[i] == 3 and (k == 1 or rng.random() < 0.5):
            j = rng.integers(k)
            b[i, j] = a[j] @ np.where(a[j] > 0, upper, lower) + 10.0 ** rng.uniform(-3, 0)
        elif kind[i] == 3:
            b[i, 0] = a[0] @ t[i]
            a[1], b[i, 1] = -a[0], -b[i, 0] + 10.0 ** rng.uniform(-3, 0)
    scale = 10.0 ** rng.uniform(-8, 8, (n, k))
    return u_ref, A * scale[..., None], b * scale, lower, upper, kind


def _normalised(A, b):
    """Each row over its norm (a zero row as it is): the oracle's own, not the library's."""
    norm = np.linalg.norm(A, axis=2)
    norm = np.where(norm > 0, norm, 1.0)
    return A / norm[..., None], b / norm


def _oracle(u_ref, A, b, lower, upper):
    """Clarabel on the normalised problem: its ``u``, where it solves the QP, and where a point of
    the box has slack ``>= 1e-6`` on every row (the margin LP's point checked here)."""
    An, bn = _normalised(A, b)
    u, solved = clarabel_qp(u_ref, An, bn, lower, upper)
    t, point = clarabel_margin(An, bn, lower, upper)
    slack = np.einsum("nkm,nm->nk", An, point) - bn
    inside = np.all((point >= lower - 1e-9) & (point <= upper + 1e-9), axis=1)
    return u, solved, (t >= 1e-6) & (slack.min(axis=1) >= 1e-6 - 1e-9) & inside


def _judge(sol, u_ref, A, b, lower, upper, oracle):
    """``(wrong infeasible, wrong feasible, cost off, u off)`` masks of one solver's answers."""
    An, bn = _normalised(A, b)
    u_c, solved, margin = oracle
    f = sol.feasible
    terms = An * sol.u[:, None, :]
    slack = terms.sum(axis=2) - bn
    meets = np.all(slack >= -1e-9 * (1 + np.abs(bn) + np.abs(terms).sum(axis=2)), axis=1)
    inside = np.all((sol.u >= lower - 1e-9 * (1 + np.abs(lower))) & (sol.u <= upper + 1e-9 * (1 + np.abs(upper))),
                    axis=1)
    both = f & solved
    cost, cost_c = ((sol.u - u_ref) ** 2).sum(axis=1), ((u_c - u_ref) ** 2).sum(axis=1)
    # Clarabel's u is good to ~1e-8 at |u_ref| ~ 1, not at 1e8 (there its cost ties ours to 1e-13)
    moderate = np.abs(u_ref).max(axis=1) <= 100
    u_off = both & moderate & (np.abs(sol.u - u_c).max(axis=1) > 1e-6)
    return ~f & margin, f & (~meets | ~inside | ~solved), both & (np.abs(cost - cost_c) > 1e-8 * (1 + cost_c)), u_off


def _filter(m, k, A, b, lower, upper, backend):
    """A SafetyFilter whose constraints are the instances' own: ``x_dot = u`` (``g = I``, ``f = 0``),
    a user barrier ``h = -b`` with gradient ``A`` read by the instance index ``x_0``, ``gamma = 1``;
    its rows are then ``A u >= b`` to the bit."""
    def barrier(x, region):
        i = x[:, 0].astype(int)
        return BarrierValue(-b[i], A[i])

    system = FunctionalSystem(f=np.zeros_like, g=lambda x: np.broadcast_to(np.eye(m), (len(x), m, m)),
                              position=lambda x: np.stack([x[:, 0], np.zeros(len(x))], -1),
                              position_jacobian=lambda x: np.broadcast_to(np.eye(2, m), (len(x), 2, m)),
                              u_min=lower, u_max=upper, state_dim=m)
    return SafetyFilter(system=system, d_safe=0.0, gamma=1.0, backend=backend, barrier=barrier)


@pytest.mark.parametrize("m, k", SHAPES, ids=[f"m{m}-K{k}" for m, k in SHAPES])
def test_solvers_against_clarabel_on_the_normalised_problem(m, k):
    """Exact (one input or one constraint) and daqp, directly and through SafetyFilter: zero wrong
    infeasible flags, zero wrong feasible ones, the cost of Clarabel's optimum, and the instances
    of each kind that were meant, Clarabel agreeing with their construction."""
    rng = np.random.default_rng(2400 + 10 * m + k)
    solvers = {"daqp": solve_qp_daqp, "filter daqp": "daqp"}
    if k == 1 or m == 1:
        solvers.update({"exact": solve_cbf_qp, "filter auto": "auto"})
    keys = ("wrong infeasible", "wrong feasible", "cost off", "u off", "feasible", "tight, Clarabel solves, we do not")
    counts = {name: dict.fromkeys(keys, 0) for name in solvers}
    kinds, oracle_counts = dict.fromkeys(KINDS, 0), dict.fromkeys(("solved", "margin"), 0)
    for _ in range(BOXES):
        u_ref, A, b, lower, upper, kind = _instances(rng, m, k, BATCH)
        oracle = _oracle(u_ref, A, b, lower, upper)
        for j, name in enumerate(KINDS):
            kinds[name] += int((kind == j).sum())
        assert oracle[2][kind == 0].all() and not oracle[1][kind == 3].any()  # as constructed
        oracle_counts["solved"] += int(oracle[1].sum())
        oracle_counts["margin"] += int(oracle[2].sum())
        x = np.zeros((BATCH, m))
        x[:, 0] = np.arange(BATCH)
        region = BoxRegion(np.zeros((BATCH, 1, 2)), np.ones(2))
        for name, solver in solvers.items():
            if isinstance(solver, str):  # through the filter: its u where feasible, the fallback elsewhere
                out = _filter(m, k, A, b, lower, upper, solver)(x, u_ref, region)
                direct = (solve_cbf_qp if name == "filter auto" else solve_qp_daqp)(u_ref, A, b, lower, upper)
                np.testing.assert_array_equal(out.feasible, direct.feasible, err_msg=name)
                np.testing.assert_array_equal(out.u[out.feasible], direct.u[direct.feasible], err_msg=name)
                assert not out.fault.any()
                sol = direct._replace(u=out.u, feasible=out.feasible)
            else:
                sol = solver(u_ref, A, b, lower, upper)
                assert np.all(sol.multiplier >= 0), name
            for key, mask in zip(("wrong infeasible", "wrong feasible", "cost off", "u off"),
                                 _judge(sol, u_ref, A, b, lower, upper, oracle)):
                counts[name][key] += int(mask.sum())
            counts[name]["feasible"] += int(sol.feasible.sum())
            # conservative, not wrong: tight or degenerate, met at best within rounding
            counts[name][keys[-1]] += int((~sol.feasible & oracle[1] & ~oracle[2]).sum())
    summary = f"m={m}, K={k}: kinds {kinds}, Clarabel {oracle_counts}, solvers {counts}"
    print(summary)  # pytest -s shows the counts
    assert kinds == dict.fromkeys(KINDS, BOXES * BATCH // 4), summary
    for name in solvers:
        assert counts[name]["wrong infeasible"] == counts[name]["wrong feasible"] == 0, summary
        assert counts[name]["cost off"] == counts[name]["u off"] == 0, summary
        # every instance with a margin is solved; the others (tight, degenerate) as rounding decides
        assert oracle_counts["margin"] <= counts[name]["feasible"] <= oracle_counts["margin"] + BOXES * BATCH // 2, \
            summary


# the two instances of issue 24, item 4
ISSUE_A = dict(u_ref=np.array([[1e8, -1e8, 1e8]]), A=np.array([[[0.18988765, 1.48469425, -1.64485066]]]),
               b=np.array([[-3.94835851]]), lower=np.array([-0.82447283, -0.80232238, -2.87013223]),
               upper=np.array([2.33318462, 1.88108115, 2.43866401]))
ISSUE_B = dict(u_ref=np.array([[-0.1974508929795462, 1.442216919535677]]),
               A=np.array([[[-5.579439683679681e-07, 5.393193332862323e-07],
                            [5.025105669394311e-07, -6.240803494060018e-07]]]),
               b=np.array([[-4.426248874677917e-07, -8.677619388200949e-07]]),
               lower=np.array([-1.3985456799938982, -2.585348044502142]),
               upper=np.array([0.18106612807081204, 1.8086158903645633]))


def _assert_meets(u, A, b, lower, upper):
    """``u`` meets every normalised row within rounding (``1e-9`` of the sizes) and the box."""
    An, bn = _normalised(A, b)
    terms = An * u[:, None, :]
    slack = terms.sum(axis=2) - bn
    assert np.all(slack >= -1e-9 * (1 + np.abs(bn) + np.abs(terms).sum(axis=2))), slack.min()
    assert np.all((u >= lower) & (u <= upper)), u


@pytest.mark.parametrize("instance, solvers", [(ISSUE_A, (solve_cbf_qp, solve_qp_daqp)), (ISSUE_B, (solve_qp_daqp,))],
                         ids=["a-exact-one-constraint-u_ref-1e8", "b-daqp-rows-1e-6"])
def test_the_issue_instances_are_feasible(instance, solvers):
    """(a) |u_ref| = 1e8, the best corner's slack 11.9: the search's point missed by 1.25e-8;
    (b) rows of norm 1e-6: daqp returned u_ref as optimal. Both feasible, u meets every row and the
    box, the cost is Clarabel's, and SafetyFilter applies it (not the fallback)."""
    u_ref, A, b, lower, upper = instance.values()
    u_c, solved = clarabel_qp(u_ref, *_normalised(A, b), lower, upper)
    assert solved.all()
    for solver in solvers:
        sol = solver(u_ref, A, b, lower, upper)
        assert sol.feasible.all() and sol.active.all(), solver.__name__
        _assert_meets(sol.u, A, b, lower, upper)
        cost, cost_c = ((sol.u - u_ref) ** 2).sum(), ((u_c - u_ref) ** 2).sum()
        assert abs(cost - cost_c) <= 1e-9 * cost_c, (solver.__name__, cost, cost_c)
    m, k = A.shape[2], A.shape[1]
    for backend in ("auto", "exact", "daqp") if k == 1 else ("auto", "daqp"):
        out = _filter(m, k, A, b, lower, upper, backend)(np.zeros((1, m)), u_ref, BoxRegion(np.zeros((1, 1, 2)),
                                                                                            np.ones(2)))
        assert out.feasible.all() and not out.fault.any(), backend
        _assert_meets(out.u, A, b, lower, upper)


def test_the_issue_statistics_are_zero():
    """The issue's two counts, on instances feasible by construction (a point of the box ``>= 1e-3``
    inside every normalised row): (a) 20 000 one-constraint instances, m = 2 and 3, ``|u_ref|``
    about 1e8 (827 were called infeasible); (b) 3 000 instances of two constraints on two inputs,
    rows scaled by 1e-6, through daqp (2 472 were)."""
    rng = np.random.default_rng(24)
    flagged = {}
    for m in (2, 3):
        n = 10_000
        lower, upper = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
        a = rng.normal(size=(n, 1, m))
        t = rng.uniform(lower, upper, (n, m))
        b = np.einsum("nkm,nm->nk", a, t) - 1e-3 * np.linalg.norm(a, axis=2)
        u_ref = rng.choice([-1.0, 1.0], (n, m)) * 1e8 * rng.uniform(0.5, 1.5, (n, m))
        sol = solve_cbf_qp(u_ref, a, b, lower, upper)
        flagged[f"exact m={m}"] = int((~sol.feasible).sum())
        _assert_meets(sol.u, a, b, lower, upper)
    n, m = 3000, 2
    lower, upper = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
    A = rng.normal(size=(n, 2, m))
    t = rng.uniform(lower, upper, (n, m))
    b = np.einsum("nkm,nm->nk", A, t) - 1e-3 * np.linalg.norm(A, axis=2)
    u_ref = t + rng.normal(size=(n, m))
    sol = solve_qp_daqp(u_ref, 1e-6 * A, 1e-6 * b, lower, upper)
    flagged["daqp rows 1e-6"] = int((~sol.feasible).sum())
    _assert_meets(sol.u, A, b, lower, upper)
    assert flagged == {"exact m=2": 0, "exact m=3": 0, "daqp rows 1e-6": 0}, flagged
