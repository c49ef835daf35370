"""Test helper shared by several test modules."""

import numpy as np


class OraclePredictor:
    """The true mean velocity phi(X_t, Y_t) of ``agent``, read from the last joint state of the window."""

    history = 1

    def __init__(self, agent):
        self.agent = agent

    def predict(self, windows):
        z = windows[:, -1].astype(np.float64)
        return self.agent.mean_velocity(z[:, 0:2], z[:, 2:4], z[:, 4:].reshape(len(z), -1, 2))


def _clarabel_settings():
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    return settings


def clarabel_qp(u_ref, A, b, u_min, u_max):
    """An independent solver of ``min ||u - u_ref||^2 s.t. A u >= b, u_min <= u <= u_max``, one
    Clarabel (interior point) solve per row: ``u: (batch, m)`` (NaN where not solved) and
    ``solved: (batch,)`` bool (False where Clarabel proves the problem infeasible).

    A zero row of ``A`` is not given to Clarabel (which cannot always decide ``0 >= b`` for a tiny
    ``b > 0``): it is met iff ``b <= 0``."""
    import clarabel
    from scipy import sparse

    batch, k, m = A.shape
    settings = _clarabel_settings()
    eye = np.eye(m)
    P = sparse.csc_matrix(2.0 * eye)
    u = np.full((batch, m), np.nan)
    solved = np.zeros(batch, bool)
    for i in range(batch):
        rows = np.any(A[i] != 0, axis=1)
        if np.any(b[i][~rows] > 0):
            continue
        G = sparse.csc_matrix(np.vstack([-A[i][rows], eye, -eye]))  # G u + s = h, s >= 0
        h = np.r_[-b[i][rows], u_max, -u_min]
        cone = [clarabel.NonnegativeConeT(int(rows.sum()) + 2 * m)]
        result = clarabel.DefaultSolver(P, -2.0 * u_ref[i], G, h, cone, settings).solve()
        if result.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            u[i], solved[i] = result.x, True
        elif result.status not in (clarabel.SolverStatus.PrimalInfeasible,
                                   clarabel.SolverStatus.AlmostPrimalInfeasible):
            raise RuntimeError(f"Clarabel returned {result.status} on instance {i}")
    return u, solved


def clarabel_margin(A, b, u_min, u_max, cap=1.0):
    """The largest slack met on every row at once, ``max t s.t. A u - b >= t, u_min <= u <= u_max,
    t <= cap`` (an LP, always feasible), by Clarabel: ``t: (batch,)`` and its ``u: (batch, m)``.
    A zero row is left out where ``b <= 0`` (it is met by every ``u``), and gives ``t = -b`` at most
    where ``b > 0``. ``A: (batch, K, m)``, ``b: (batch, K)``, bounds ``(m,)``."""
    import clarabel
    from scipy import sparse

    batch, k, m = A.shape
    settings = _clarabel_settings()
    t, u = np.full(batch, np.nan), np.full((batch, m), np.nan)
    c = np.r_[np.zeros(m), -1.0]  # minimise -t over (u, t)
    box = np.hstack([np.vstack([np.eye(m), -np.eye(m)]), np.zeros((2 * m, 1))])
    for i in range(batch):
        rows = np.any(A[i] != 0, axis=1)
        top = min(cap, float(np.min(-b[i][~rows], initial=np.inf)))
        G = sparse.csc_matrix(np.vstack([np.hstack([-A[i][rows], np.ones((rows.sum(), 1))]), box,
                                         np.r_[np.zeros(m), 1.0][None]]))
        h = np.r_[-b[i][rows], u_max, -u_min, top]
        result = clarabel.DefaultSolver(sparse.csc_matrix((m + 1, m + 1)), c, G, h,
                                        [clarabel.NonnegativeConeT(int(rows.sum()) + 2 * m + 1)], settings).solve()
        if result.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            raise RuntimeError(f"Clarabel returned {result.status} on the margin LP of instance {i}")
        u[i], t[i] = result.x[:m], result.x[m]
    return t, u
