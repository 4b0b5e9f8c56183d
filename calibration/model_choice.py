"""Which distortion terms each camera gets (docs/calibration-method.md, step 5).

:func:`choose_distortion` adds k2, or p1 and p2, to a camera when they lower the BIC
``chi^2 + k ln n``. The chi^2 they would remove is computed from the linearised problem at the
solution (the score test), without refitting.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.lsq import FitState, solve_lsq
from calibration.options import FitOptions


#: The distortion terms the model choice may add to a camera, and their option names.
EXTENSIONS = {"k2": ("k2",), "tangential": ("p1", "p2")}


def choose_distortion(state: FitState, opts: FitOptions) -> tuple[FitState, dict]:
    """BIC per camera for k2 and for p1, p2 (docs/calibration-method.md, step 5); returns the chosen fit.

    The chi^2 a camera's extra terms would remove is computed without refitting, from the
    linearised problem at the solution (the score test): with J the whitened Jacobian, r the
    residuals, J_e the new columns (central differences), A = J^T J, B = J^T J_e, c = J^T r:
    ``dchi2 = g^T (J_e^T J_e - B^T A^-1 B)^-1 g`` with ``g = J_e^T r - B^T A^-1 c`` (the
    augmented least squares' reduction beyond the current fit). The terms are nearly linear
    about 0, so this is the refit's reduction to well below the threshold ``k ln n``."""
    model = state.model
    n = state.n_res
    out = {"criterion": "BIC = chi2 + k ln n (k: parameters, n: residuals); a camera gets k2 (k = 1) or "
                        "p1, p2 (k = 2) when they reduce chi2 by more than k ln n", "n_residuals": n,
           "threshold_chi2": 2.0 * math.log(n), "threshold_chi2_k2": math.log(n), "cameras": {}}
    modes = {"k2": opts.k2, "tangential": opts.tangential}
    from scipy.linalg import cho_factor, cho_solve

    jac = state.jac
    jtj = (jac.T @ jac).toarray() if hasattr(jac, "toarray") else jac.T @ jac
    r = model.residuals(state.x, state.obs, state.sigma)
    c = np.asarray(jac.T @ r).ravel()
    chol = cho_factor(jtj)
    a_c = cho_solve(chol, c)
    add: dict[int, list[str]] = {}
    n_rows = r.size
    for i, cam in enumerate(model.nominal):
        entry = {}
        for ext, pars in EXTENSIONS.items():
            if modes[ext] != "auto" or all(p in model.starts[i].free for p in pars):
                entry[ext] = {"used": all(p in model.starts[i].free for p in pars), "delta_chi2": None}
                continue
            m2, x2 = model.with_free(i, tuple(model.starts[i].free) + pars, state.x)
            cols = [m2.names.index(f"{cam.name}.{p}") for p in pars]
            je = np.zeros((n_rows, len(cols)))
            for k, col in enumerate(cols):
                h = 1e-6 if pars[0] == "k2" else 1e-7
                xp, xm = x2.copy(), x2.copy()
                xp[col] += h
                xm[col] -= h
                je[:, k] = (m2.residuals(xp, state.obs, state.sigma) - m2.residuals(xm, state.obs, state.sigma)) / (2 * h)
            # Schur complement of the augmented normal matrix: the reduction the new columns
            # bring beyond what the old ones already take, (g - B^T A^-1 c)^T S^-1 (...)
            b = np.asarray(jac.T @ je)
            a_b = cho_solve(chol, b)
            schur = je.T @ je - b.T @ a_b
            g = je.T @ r - b.T @ a_c
            dchi2 = float(g @ np.linalg.solve(schur, g))
            threshold = len(pars) * math.log(n)
            accept = dchi2 > threshold
            entry[ext] = {"used": bool(accept), "delta_chi2": dchi2, "threshold": threshold,
                          "delta_bic": float(-dchi2 + threshold)}
            if accept:
                add.setdefault(i, []).extend(pars)
        out["cameras"][cam.name] = entry
    if not add:
        return state, out
    m, x = model, state.x
    for i, pars in add.items():
        m, x = m.with_free(i, tuple(m.starts[i].free) + tuple(pars), x)
    return solve_lsq(m, state.obs, state.sigma, x, max_nfev=opts.max_nfev), out
