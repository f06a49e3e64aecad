"""The box-constrained QP of one IK tick in Warp functions: Cholesky solve and a primal active-set method.

A primal active-set method on the box (Nocedal & Wright, Alg. 16.3), exact for this strictly
convex QP: start at clip(0, lo, hi); solve the equality-constrained QP on the free variables (the
bound ones held at their bounds) by Cholesky of the masked 6x6 H; if the step leaves the box, go
as far as the first bound, fix it and repeat; else release the bound variable with the most
negative multiplier (gradient sign), if any. Most ticks have no active bound and cost one
Cholesky. It finds the same unique minimizer as mink's daqp (a dual active-set method); they
differ only by float32 vs float64 rounding, by daqp's primal tolerance (it may sit up to ~1e-6
outside a bound, ours is exactly on it) and by our multiplier tolerance (1e-6 of |c|_inf).
Iterations are capped at 4 n = 24 (expert plans need 1; at most 10 seen with all six joints pushed
past their limits); the iterate is feasible throughout.
"""

import functools
from types import SimpleNamespace

import warp as wp


@functools.cache
def qp_funcs(nv: int) -> SimpleNamespace:
    """`chol_solve`, `solve_fixed` and `box_qp` for `nv` variables (fixed-size vector and matrix types)."""
    vecn = wp.types.vector(nv, float)
    veci = wp.types.vector(nv, int)
    matn = wp.types.matrix((nv, nv), float)
    max_qp_iter = 4 * nv

    @wp.func
    def chol_solve(M: matn, b: vecn) -> vecn:
        """x = M^-1 b for a symmetric positive definite M (Cholesky, forward and back substitution)."""
        L = matn()
        for j in range(nv):
            s = M[j, j]
            for k in range(j):
                s = s - L[j, k] * L[j, k]
            djj = wp.sqrt(wp.max(s, 1.0e-30))
            L[j, j] = djj
            for i in range(j + 1, nv):
                t = M[i, j]
                for k in range(j):
                    t = t - L[i, k] * L[j, k]
                L[i, j] = t / djj
        y = vecn()
        for i in range(nv):
            s = b[i]
            for k in range(i):
                s = s - L[i, k] * y[k]
            y[i] = s / L[i, i]
        x = vecn()
        for ii in range(nv):
            i = nv - 1 - ii
            s = y[i]
            for k in range(i + 1, nv):
                s = s - L[k, i] * x[k]
            x[i] = s / L[i, i]
        return x

    @wp.func
    def solve_fixed(H: matn, c: vecn, x: vecn, fixed: veci) -> vecn:
        """Minimizer of 1/2 y^T H y + c^T y subject to y_i = x_i for every fixed i."""
        M = matn()
        b = vecn()
        for i in range(nv):
            if fixed[i] != 0:
                M[i, i] = 1.0
                b[i] = x[i]
            else:
                s = -c[i]
                for j in range(nv):
                    if fixed[j] != 0:
                        s = s - H[i, j] * x[j]
                    else:
                        M[i, j] = H[i, j]
                b[i] = s
        return chol_solve(M, b)

    @wp.func
    def box_qp(H: matn, c: vecn, lo: vecn, hi: vecn) -> vecn:
        """argmin 1/2 x^T H x + c^T x on lo <= x <= hi (lo <= hi), primal active set (module docstring)."""
        x = vecn()
        fixed = veci()  # 0 free, -1 at lo, +1 at hi
        cmax = wp.float32(0.0)
        for i in range(nv):
            cmax = wp.max(cmax, wp.abs(c[i]))
            if lo[i] > 0.0:
                x[i] = lo[i]
                fixed[i] = -1
            elif hi[i] < 0.0:
                x[i] = hi[i]
                fixed[i] = 1
        lam_tol = 1.0e-6 * cmax
        for _it in range(max_qp_iter):
            y = solve_fixed(H, c, x, fixed)
            alpha = wp.float32(1.0)
            block = wp.int32(-1)
            side = wp.int32(0)
            for i in range(nv):
                if fixed[i] == 0:
                    if y[i] < lo[i]:
                        a = (lo[i] - x[i]) / (y[i] - x[i])
                        if a < alpha:
                            alpha = a
                            block = i
                            side = -1
                    elif y[i] > hi[i]:
                        a = (hi[i] - x[i]) / (y[i] - x[i])
                        if a < alpha:
                            alpha = a
                            block = i
                            side = 1
            if block >= 0:
                for i in range(nv):
                    if fixed[i] == 0:
                        x[i] = x[i] + alpha * (y[i] - x[i])
                if side < 0:
                    x[block] = lo[block]
                else:
                    x[block] = hi[block]
                fixed[block] = side
                continue
            x = y
            # Optimality: the gradient must push every bound variable into its bound.
            g = H @ x + c
            worst = -lam_tol
            release = wp.int32(-1)
            for i in range(nv):
                lam = wp.float32(0.0)
                if fixed[i] < 0:
                    lam = g[i]
                elif fixed[i] > 0:
                    lam = -g[i]
                if lam < worst:
                    worst = lam
                    release = i
            if release < 0:
                break
            fixed[release] = 0
        return x

    return SimpleNamespace(chol_solve=chol_solve, solve_fixed=solve_fixed, box_qp=box_qp)
