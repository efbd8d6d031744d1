"""The SCP iteration in compiled code (numba): the GP-mean rollout with its GP quantities, the
information term with its gradient and Hessian, the uncertainty margins and the QP data, for the
compiled engine (`engine`); and the track's queries behind the starts (the reference, the
pure-pursuit start and the border rows).

Each kernel writes out once more a formula of the numpy reference, which names it, and is tested
against it (tests/control/test_engine.py: to 1e-10 on well-conditioned models; on ill-conditioned ones to
their rounding, which the summation order moves). The arrays are a `GPStack`'s (`GPStack.kernel_arrays`),
C-contiguous float64, with the GP axis first. numba compiles per dtype and rank, not per shape, and
caches the machine code on disk (`cache=True`), so a refit that changes N compiles nothing and a
second process only loads it.

Written as plain loops, with BLAS (`np.dot`) for the products of size N^2 and LAPACK only for the
eigendecomposition: numba's front end takes several times longer over array expressions, slice
assignments and the error handling of its LAPACK wrappers than over loops (a first compile of 37 s
against about 20 s here, docs/speed.md); for the Cholesky factor of an M x M matrix (M = H <= 30) a loop
is also faster than the wrapper's call.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from numba import njit, types

from .engine import LOGDET, MARGINAL, NONE, VARIANCE

_jit = njit(cache=True, nogil=True)


@_jit
def _cholesky(A, L):
    """L = chol(A) for a small SPD matrix A (M, M) in place of L; False where A is not numerically
    positive definite (a pivot <= 0)."""
    M = A.shape[0]
    for j in range(M):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, M):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@_jit
def _spd_inverse(L):
    """A^-1 from A's Cholesky factor L: L^-T L^-1."""
    M = L.shape[0]
    Li = np.zeros((M, M))
    for j in range(M):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, M):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    B = np.empty((M, M))
    for i in range(M):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, M):
                s += Li[k, i] * Li[k, j]
            B[i, j] = s
            B[j, i] = s
    return B


@_jit
def _transpose(A):
    """A^T, C-contiguous."""
    m, n = A.shape
    out = np.empty((n, m))
    for i in range(m):
        for j in range(n):
            out[j, i] = A[i, j]
    return out


@_jit
def _times_factor(A, panels, width, lower):
    """A L^-1 (`lower`) or A L^-T (m, N) from one GP's `KernelArrays.Linv_panels` or `LinvT_panels`:
    block column j0..j1 of the product is A's columns times the factor's rows that can be nonzero
    there, j0..N of L^-1 or 0..j1 of L^-T (one block of width N: the full product)."""
    m, N = A.shape
    if width >= N:
        return np.dot(A, panels[:N * N].reshape((N, N)))
    # AT[r0:r1].T is A's columns r0..r1 as an F-ordered view, which np.dot takes; a column slice of A
    # itself is neither C- nor F-contiguous.
    AT = _transpose(A)
    out = np.empty((m, N))
    off = 0
    for j0 in range(0, N, width):
        j1 = min(j0 + width, N)
        r0, r1 = (j0, N) if lower else (0, j1)
        w, rows = j1 - j0, r1 - r0
        block = np.dot(AT[r0:r1].T, panels[off:off + rows * w].reshape((rows, w)))
        for i in range(m):
            for j in range(w):
                out[i, j0 + j] = block[i, j]
        off += rows * w
    return out


@_jit
def _gp_query(Xs, inv_l, Zt, c, LinvT_panels, width, alpha, sf2, noise, K_last, mean_last):
    """Every GP's posterior at X* (M, d) (`GPStack.linearize`): K(X*, X), V^T = K(X*, X) L^-T,
    K(X*, X*), the latent covariance and its diagonal, the means, the Cholesky factor of
    A = cov + sn2 I and log det A; and whether every A was numerically positive definite. The last
    GP's K(X*, X) and means are given (`evaluate` computes them first)."""
    G, d, N = Zt.shape
    M = Xs.shape[0]
    Ksx = np.empty((G, M, N))
    Vt = np.empty((G, M, N))
    Kss = np.empty((G, M, M))
    cov = np.empty((G, M, M))
    LA = np.zeros((G, M, M))
    var = np.empty((G, M))
    mean = np.empty((G, M))
    logdet = np.empty(G)
    Zs = np.empty((M, d))
    K = np.empty((M, N))
    ok = True
    for g in range(G):
        for m in range(M):
            for k in range(d):
                Zs[m, k] = Xs[m, k] * inv_l[g, k]
        if g == G - 1:
            K = K_last
            for m in range(M):
                mean[g, m] = mean_last[m]
        else:
            for m in range(M):
                zz = 0.0
                for k in range(d):
                    zz += Zs[m, k] * Zs[m, k]
                mu = 0.0
                for n in range(N):
                    s = 0.0
                    for k in range(d):
                        s += Zs[m, k] * Zt[g, k, n]
                    K[m, n] = math.exp(s - 0.5 * zz + c[g, n])
                    mu += K[m, n] * alpha[g, n]
                mean[g, m] = mu
        V = _times_factor(K, LinvT_panels[g], width, False)
        VV = np.dot(V, V.T)
        A = np.empty((M, M))
        for i in range(M):
            for j in range(M):
                r2 = 0.0
                for k in range(d):
                    r2 += (Zs[i, k] - Zs[j, k]) ** 2
                Kss[g, i, j] = sf2[g] * math.exp(-0.5 * r2)
                cov[g, i, j] = Kss[g, i, j] - VV[i, j]
                A[i, j] = cov[g, i, j]
            var[g, i] = cov[g, i, i]
            A[i, i] += noise[g]
            for n in range(N):
                Ksx[g, i, n] = K[i, n]
                Vt[g, i, n] = V[i, n]
        L = np.zeros((M, M))
        if _cholesky(A, L):
            ld = 0.0
            for i in range(M):
                ld += math.log(L[i, i])
                for j in range(M):
                    LA[g, i, j] = L[i, j]
            logdet[g] = 2.0 * ld
        else:
            logdet[g] = np.nan
            ok = False
    return Ksx, Vt, Kss, cov, LA, var, mean, logdet, ok


@_jit
def _weighted_grad(P, Y, Xs, il2, out, scale):
    """out += scale * T(P, Y)_i, T(P, Y)_i = sum_n P_in (y_n - x_i) / l^2 (`StackLinearization._weighted_grad`):
    P (M, R), Y (R, d), Xs (M, d) -> (M, d)."""
    M, R = P.shape
    d = Xs.shape[1]
    for i in range(M):
        tot = 0.0
        for n in range(R):
            tot += P[i, n]
        for k in range(d):
            s = 0.0
            for n in range(R):
                s += P[i, n] * Y[n, k]
            out[i, k] += scale * (s - tot * Xs[i, k]) * il2[k]


@_jit
def _mean_grad(Xs, X, Ksx, alpha, il2):
    """(G, M, d) d mu_i / d x_i of every GP."""
    G, M, N = Ksx.shape
    out = np.zeros((G, M, Xs.shape[1]))
    P = np.empty((M, N))
    for g in range(G):
        for m in range(M):
            for n in range(N):
                P[m, n] = alpha[g, n] * Ksx[g, m, n]
        _weighted_grad(P, X, Xs, il2[g], out[g], 1.0)
    return out


@_jit
def _normal_std(theta, mean_grad, cov, normal):
    """(error weights (3, H, H), std of n_k . p_{k+1}) of a rollout (`margins.normal_std`)."""
    H = normal.shape[0]
    Q = np.zeros((H, 2))
    qx = qy = 0.0
    for k in range(H):
        st, ct = math.sin(theta[k]), math.cos(theta[k])
        qx += -st * mean_grad[0, k, 0] + ct * mean_grad[0, k, 1]
        qy += -st * mean_grad[1, k, 0] + ct * mean_grad[1, k, 1]
        Q[k, 0], Q[k, 1] = qx, qy
    w = np.zeros((3, H, H))
    for k in range(H):
        nqk = normal[k, 0] * Q[k, 0] + normal[k, 1] * Q[k, 1]
        for j in range(k + 1):
            w[0, k, j] = normal[k, 0]
            w[1, k, j] = normal[k, 1]
            if j < k:
                w[2, k, j] = nqk - (normal[k, 0] * Q[j, 0] + normal[k, 1] * Q[j, 1])
    std = np.empty(H)
    for k in range(H):
        s = 0.0
        for g in range(3):
            for m in range(H):
                t = 0.0
                for n in range(H):
                    t += cov[g, m, n] * w[g, k, n]
                s += w[g, k, m] * t
        std[k] = math.sqrt(max(s, 0.0))
    return w, std


@_jit
def evaluate(U, state, dt, mid_speed, X, inv_l, Zt, c, LinvT_panels, width, alpha, sf2, noise, il2,
             objective, info_weight, tracking, q_weight, r_weight, reference,
             rows, Mv, Mp, e, normal, kappa, cap, penalty):
    """The GP-mean rollout of the inputs U (H, 2) from `state` and everything a `Rollout` holds
    (`Controller._rollout_numpy`); with `rows` also the penalised rows' values g(U) (with kappa > 0
    and the margins, `PenalisedRows.value`) and the merit."""
    H = U.shape[0]
    G, d, N = Zt.shape
    v = np.empty(H + 1)
    v[0] = state[3]
    for k in range(H):
        v[k + 1] = v[k] + dt * U[k, 0]
    Xs = np.zeros((H, d))
    for k in range(H):
        Xs[k, 2] = v[k] + 0.5 * dt * U[k, 0] if mid_speed else v[k]
        Xs[k, 3] = U[k, 1]
    # GP_theta's kernel row and means first (it ignores the cos/sin columns, where its inverse length
    # scales are 0, so these are the numbers _gp_query would compute): its headings are the others' inputs.
    theta = np.empty(H + 1)
    theta[0] = state[2]
    K_theta = np.empty((H, N))
    mu_theta = np.empty(H)
    for k in range(H):
        zz = 0.0
        for j in range(2, d):
            zz += (Xs[k, j] * inv_l[2, j]) ** 2
        mu = 0.0
        for n in range(N):
            s = 0.0
            for j in range(2, d):
                s += Xs[k, j] * inv_l[2, j] * Zt[2, j, n]
            K_theta[k, n] = math.exp(s - 0.5 * zz + c[2, n])
            mu += K_theta[k, n] * alpha[2, n]
        mu_theta[k] = mu
        theta[k + 1] = theta[k] + mu
        Xs[k, 0], Xs[k, 1] = math.cos(theta[k]), math.sin(theta[k])
    Ksx, Vt, Kss, cov, LA, var, mean, logdet, ok = _gp_query(Xs, inv_l, Zt, c, LinvT_panels, width, alpha, sf2, noise,
                                                             K_theta, mu_theta)
    pos = np.empty((H + 1, 2))
    pos[0, 0], pos[0, 1] = state[0], state[1]
    for k in range(H):
        pos[k + 1, 0] = pos[k, 0] + mean[0, k]
        pos[k + 1, 1] = pos[k, 1] + mean[1, k]
    info = 0.0
    for g in range(G):
        if objective == LOGDET:
            info += logdet[g]
        elif objective == MARGINAL:
            for k in range(H):
                info += math.log(var[g, k] + noise[g])
        elif objective == VARIANCE:
            for k in range(H):
                info += var[g, k]
    cost = 0.0
    if tracking:
        for k in range(H):
            for j in range(2):
                cost += U[k, j] ** 2 * r_weight[j] + (pos[k + 1, j] - reference[k, j]) ** 2 * q_weight[j]
    mean_grad = _mean_grad(Xs, X, Ksx, alpha, il2)
    n_rows = Mv.shape[0] if rows else 0
    violation = np.empty(n_rows)
    weights = np.zeros((3, H, H))
    std = np.zeros(H)
    tightening = np.zeros(H)
    merit = np.nan
    if rows:
        for r in range(n_rows):
            s = -e[r]
            for k in range(H):
                s += Mv[r, k] * v[k + 1] + Mp[r, 2 * k] * pos[k + 1, 0] + Mp[r, 2 * k + 1] * pos[k + 1, 1]
            violation[r] = s
        if kappa.shape[0] > 0:  # the lower border rows, the upper ones, then the excess rows, last
            weights, std = _normal_std(theta, mean_grad, cov, normal)
            for k in range(H):
                tightening[k] = min(kappa[k] * std[k], cap[k])
                violation[n_rows - 3 * H + k] += tightening[k]
                violation[n_rows - 2 * H + k] += tightening[k]
                violation[n_rows - H + k] += kappa[k] * std[k]
        over = 0.0
        for r in range(n_rows):
            over += max(violation[r], 0.0)
        merit = cost - info_weight * info + penalty * over
    return (v, theta, Xs, pos, Ksx, Vt, Kss, cov, LA, var, mean, logdet, ok, mean_grad, info, cost,
            violation, merit, weights, std, tightening)


@_jit
def _second_derivatives(Xs, K, X, il2, LinvT_panels, width):
    """One GP's pieces of the input Hessians (`GPStack._second_derivatives`): Rt[i, c, n] =
    (x_ic - X_nc) / l_c^2 and DKD = D K^-1 D^T as (M d, M d), D = -K(X*, X) o Rt. The columns a GP
    does not see (1 / l^2 = 0) have D = 0 and are left out of the product."""
    M, N = K.shape
    d = Xs.shape[1]
    Rt = np.empty((M, d, N))
    for i in range(M):
        for k in range(d):
            for n in range(N):
                Rt[i, k, n] = (Xs[i, k] - X[n, k]) * il2[k]
    cols = np.empty(d, dtype=np.int64)
    nc = 0
    for k in range(d):
        if il2[k] != 0.0:
            cols[nc] = k
            nc += 1
    D = np.empty((M * nc, N))
    for i in range(M):
        for a in range(nc):
            for n in range(N):
                D[i * nc + a, n] = -K[i, n] * Rt[i, cols[a], n]
    E = _times_factor(D, LinvT_panels, width, False)
    EE = np.dot(E, E.T)
    DKD = np.zeros((M * d, M * d))
    for p in range(M * nc):
        for q in range(M * nc):
            DKD[(p // nc) * d + cols[p % nc], (q // nc) * d + cols[q % nc]] = EE[p, q]
    return Rt, DKD


@_jit
def _weighted_d2k(w, K, Rt, il2):
    """sum_n w_in k(x_i, x_n) (r r^T - diag(1/l^2)),  r = (x_i - x_n) / l^2, shape (M, d, d)."""
    M, d, N = Rt.shape
    out = np.zeros((M, d, d))
    r = np.empty(d)
    for i in range(M):
        tot = 0.0
        for n in range(N):
            wk = w[i, n] * K[i, n]
            tot += wk
            for a in range(d):
                r[a] = Rt[i, a, n]
            for a in range(d):
                wr = wk * r[a]
                for b in range(d):
                    out[i, a, b] += wr * r[b]
        for a in range(d):
            out[i, a, a] -= tot * il2[a]
    return out


@_jit
def _add_entropy_hessian(Xs, K, Kss, Wt, B, X, il2, LinvT_panels, width, out):
    """out += d^2 log det(Sigma(X*) + sn2 I) / dX*^2 of one GP as (M d, M d) (`GPStack.entropy_hessian`)."""
    M, N = K.shape
    d = Xs.shape[1]
    Rt, DKD = _second_derivatives(Xs, K, X, il2, LinvT_panels, width)
    Rs = np.empty((M, M, d))
    for i in range(M):
        for j in range(M):
            for k in range(d):
                Rs[i, j, k] = (Xs[i, k] - Xs[j, k]) * il2[k]
    KR = np.empty((M * d, N))  # -D: K(X*, X) o Rt
    for i in range(M):
        for k in range(d):
            for n in range(N):
                KR[i * d + k, n] = K[i, n] * Rt[i, k, n]
    a = np.dot(KR, Wt.T)  # a_(ic)_j = d Kss_ij / d x_ic - D_ic^T K^-1 k_j
    for i in range(M):
        for k in range(d):
            for j in range(M):
                a[i * d + k, j] -= Kss[i, j] * Rs[i, j, k]
    Ba = np.dot(a, B)  # B is symmetric: (B a_(ic))_j
    aBa = np.dot(a, Ba.T)
    for i in range(M):
        for k in range(d):
            p = i * d + k
            for j in range(M):
                for l in range(d):
                    q = j * d + l
                    second = Ba[p, j] * Ba[q, i] + B[i, j] * aBa[p, q]
                    cross = 0.0
                    if i != j:
                        cross = Kss[i, j] * ((il2[k] if k == l else 0.0) - Rs[i, j, k] * Rs[i, j, l])
                    out[p, q] += 2.0 * B[i, j] * (cross - DKD[p, q]) - 2.0 * second
    wd2k = _weighted_d2k(np.dot(B, Wt), K, Rt, il2)
    for i in range(M):
        tot = 0.0
        kss = np.zeros((d, d))
        for j in range(M):
            if j != i:
                bk = B[i, j] * Kss[i, j]
                tot += bk
                for k in range(d):
                    for l in range(d):
                        kss[k, l] += bk * Rs[i, j, k] * Rs[i, j, l]
        for k in range(d):
            kss[k, k] -= tot * il2[k]
            for l in range(d):
                out[i * d + k, i * d + l] += 2.0 * (kss[k, l] - wd2k[i, k, l])


@_jit
def _var_hessian(Xs, K, Wt, X, il2, LinvT_panels, width):
    """d^2 Sigma_ii / dx_i^2 of one GP, shape (M, d, d) (`GPStack.var_hessian`)."""
    M, d = Xs.shape
    Rt, DKD = _second_derivatives(Xs, K, X, il2, LinvT_panels, width)
    out = _weighted_d2k(Wt, K, Rt, il2)
    for i in range(M):
        for k in range(d):
            for l in range(d):
                out[i, k, l] = -2.0 * (out[i, k, l] + DKD[i * d + k, i * d + l])
    return out


@_jit
def linear_model(U, theta, pos, Xs, Ksx, Vt, Kss, LA, var, mean_grad, weights, std, violation,
                 X, Linv_panels, LinvT_panels, width, il2, noise, Dv, Dal, Dvf, objective, info_weight, curvature,
                 tracking, sq, sr, reference, Mv, Mp, kappa, cap):
    """The QP data at a rollout that do not depend on rho (`Controller._linear_model`, with the
    curvature rows of `Controller._curvature_rows` appended to W): W, w0, c, T, G and h."""
    H = U.shape[0]
    nd = 2 * H
    G_, M, N = Ksx.shape
    d = Xs.shape[1]
    # The rollout's sensitivities (`Controller._sensitivities`): headings, GP inputs, positions.
    Dth = np.zeros((H + 1, nd))
    for k in range(H):
        for n in range(nd):
            Dth[k + 1, n] = Dth[k, n] + mean_grad[2, k, 2] * Dvf[k, n] + mean_grad[2, k, 3] * Dal[k, n]
    Dxp = np.empty((H * 4, nd))  # row 4 k + c: GP input c at step k
    for k in range(H):
        ct, st = math.cos(theta[k]), math.sin(theta[k])
        for n in range(nd):
            Dxp[4 * k, n] = -st * Dth[k, n]
            Dxp[4 * k + 1, n] = ct * Dth[k, n]
            Dxp[4 * k + 2, n] = Dvf[k, n]
            Dxp[4 * k + 3, n] = Dal[k, n]
    Dp = np.zeros((2 * H, nd))  # rows x_1, y_1, x_2, ...
    for k in range(H):
        for g in range(2):
            for n in range(nd):
                s = Dp[2 * (k - 1) + g, n] if k > 0 else 0.0
                for cc in range(4):
                    s += mean_grad[g, k, cc] * Dxp[4 * k + cc, n]
                Dp[2 * k + g, n] = s
    n_ls = 4 * H + nd if curvature else 4 * H
    W = np.zeros((n_ls, nd))
    w0 = np.zeros(n_ls)
    if tracking:  # the tracking cost's least squares
        for r in range(2 * H):
            for n in range(nd):
                W[r, n] = sq[r] * Dp[r, n]
            w0[r] = sq[r] * (pos[1 + r // 2, r % 2] - reference[r // 2, r % 2])
            W[2 * H + r, r] = sr[r]
            w0[2 * H + r] = sr[r] * U[r // 2, r % 2]
    T = np.empty((3 * H, nd))
    for k in range(H):
        for cc in range(3):
            for n in range(nd):
                T[3 * k + cc, n] = Dxp[4 * k + cc, n]
    n_pen = Mv.shape[0]
    Gm = np.zeros((n_pen, nd))
    h = np.empty(n_pen)
    for r in range(n_pen):
        h[r] = -violation[r]
        for k in range(H):  # each entry's own sum over k, in order, along the maps' rows
            for n in range(nd):
                Gm[r, n] += Mv[r, k] * Dv[k + 1, n] + Mp[r, 2 * k] * Dp[2 * k, n] + Mp[r, 2 * k + 1] * Dp[2 * k + 1, n]
    Wt = np.empty((G_, M, N))
    B = np.empty((G_, M, M))
    for g in range(G_):
        Wg = _times_factor(Vt[g], Linv_panels[g], width, True)
        Bg = _spd_inverse(LA[g])
        for i in range(M):
            for n in range(N):
                Wt[g, i, n] = Wg[i, n]
            for j in range(M):
                B[g, i, j] = Bg[i, j]
    if kappa.shape[0] > 0:  # `PenalisedRows.add_jacobian`: d sigma / d du through the GPs' covariances
        # d var_r / d x_mc = 2 w_rm / l_c^2 [sum_j w_rj Kss_mj (x_jc - x_mc) - sum_n u_rn K_mn (X_nc - x_mc)],
        # u = w K(X*, X) K^-1 (`GPStack.quadratic_form_grad`), as products of (H, N) and (N, M) matrices.
        dx = np.zeros((H, M * d))
        KX = np.empty((M, N))
        wX = np.empty((H, M))
        for g in range(G_):
            w = weights[g]
            u = np.dot(w, Wt[g])
            uK = np.dot(u, Ksx[g].T)
            wK = np.dot(w, Kss[g])
            for cc in range(d):
                if il2[g, cc] == 0.0:
                    continue
                for m in range(M):
                    for n in range(N):
                        KX[m, n] = Ksx[g, m, n] * X[n, cc]
                for r in range(H):
                    for m in range(M):
                        wX[r, m] = w[r, m] * Xs[m, cc]
                uKX = np.dot(u, KX.T)
                wKX = np.dot(wX, Kss[g])
                for r in range(H):
                    for m in range(M):
                        dx[r, m * d + cc] += 2.0 * w[r, m] * il2[g, cc] * (
                            wKX[r, m] - wK[r, m] * Xs[m, cc] - uKX[r, m] + uK[r, m] * Xs[m, cc])
        dvar = np.dot(dx, Dxp)
        for k in range(H):
            scale = kappa[k] / (2.0 * max(std[k], 1e-12))
            capped = kappa[k] * std[k] >= cap[k]
            for n in range(nd):
                dk = dvar[k, n] * scale
                Gm[n_pen - H + k, n] += dk
                if not capped:
                    Gm[n_pen - 3 * H + k, n] += dk
                    Gm[n_pen - 2 * H + k, n] += dk
    c = np.zeros(nd)
    if info_weight == 0 or objective == NONE:
        return W, w0, c, T, Gm, h
    # The information term's gradient in the GP inputs (`InformationTerm.gradient`), then in du.
    gx = np.zeros((M, d))
    vgs = np.zeros((G_, M, d))
    P = np.empty((M, N))
    for g in range(G_):
        if objective == LOGDET:
            BW = np.dot(B[g], Wt[g])
            for i in range(M):
                for n in range(N):
                    P[i, n] = BW[i, n] * Ksx[g, i, n]
            BK = np.empty((M, M))
            for i in range(M):
                for j in range(M):
                    BK[i, j] = B[g, i, j] * Kss[g, i, j]
            _weighted_grad(BK, Xs, Xs, il2[g], gx, 2.0)
            _weighted_grad(P, X, Xs, il2[g], gx, -2.0)
        else:
            for i in range(M):
                for n in range(N):
                    P[i, n] = Wt[g, i, n] * Ksx[g, i, n]
            _weighted_grad(P, X, Xs, il2[g], vgs[g], -2.0)
            for i in range(M):
                f = 1.0 / (var[g, i] + noise[g]) if objective == MARGINAL else 1.0
                for cc in range(d):
                    gx[i, cc] += vgs[g, i, cc] * f
    for n in range(nd):
        s = 0.0
        for k in range(H):
            for cc in range(4):
                s += gx[k, cc] * Dxp[4 * k + cc, n]
        c[n] = -info_weight * s
    if not curvature:
        return W, w0, c, T, Gm, h
    # The curvature rows (`Controller._curvature_rows`): the Hessian in the GP inputs (M d, M d),
    # through the rollout's first-order map, PSD-projected and factored (`curvature.psd_factor`).
    Hx = np.zeros((M * d, M * d))
    for g in range(G_):
        if objective == LOGDET:
            _add_entropy_hessian(Xs, Ksx[g], Kss[g], Wt[g], B[g], X, il2[g], LinvT_panels[g], width, Hx)
        else:
            vh = _var_hessian(Xs, Ksx[g], Wt[g], X, il2[g], LinvT_panels[g], width)
            for i in range(M):
                den = var[g, i] + noise[g] if objective == MARGINAL else 1.0
                for a_ in range(d):
                    for b_ in range(d):
                        hab = vh[i, a_, b_] / den
                        if objective == MARGINAL:
                            hab -= vgs[g, i, a_] * vgs[g, i, b_] / den**2
                        Hx[i * d + a_, i * d + b_] += hab
    Hd = np.dot(Dxp.T, np.dot(Hx, Dxp))
    Hn = np.empty((nd, nd))
    for i in range(nd):
        for j in range(nd):
            Hn[i, j] = -0.5 * info_weight * (Hd[i, j] + Hd[j, i])
    w, V = np.linalg.eigh(Hn)
    for r in range(nd):
        f = math.sqrt(0.5 * max(w[r], 0.0))
        for n in range(nd):
            W[4 * H + r, n] = V[n, r] * f
    return W, w0, c, T, Gm, h


# The track's queries behind the starts and the reference (`Controller.starts`, `Controller.problem`):
# `Track.project` with a hint, `Track.reference`, `Track.half_planes` and the pure-pursuit driver of
# `pilot.pursuit_inputs`, written once more on a track's `TrackArrays` (`Track.kernel_arrays`) and
# tested against them (tests/control/test_engine.py).

@_jit
def _wrap(s, length):
    s = s % length
    return 0.0 if s >= length else s


@_jit
def _last_at_most(a, x, last):
    """The index of the last entry of the sorted `a` that is <= x, clipped to [0, last]
    (`bisect.bisect_right(a, x) - 1`, as the Python back ends do)."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return min(max(lo - 1, 0), last)


@_jit
def _eval1(t, s):
    """`SegmentGeometry.eval1` / `SplineGeometry.eval1` at a wrapped s: (x, y, tx, ty, curvature)."""
    if t.kind == 0:
        seg = t.segments
        i = _last_at_most(seg[0], s, seg.shape[1] - 1)
        ds, k = s - seg[0, i], seg[4, i]
        half = 0.5 * k * ds
        chord = ds * (math.sin(half) / half if half != 0.0 else 1.0)
        th = seg[3, i]
        x, y = seg[1, i] + chord * math.cos(th + half), seg[2, i] + chord * math.sin(th + half)
        th = th + k * ds
        return x, y, math.cos(th), math.sin(th), k
    i = _last_at_most(t.offset_breaks, s, t.offset_breaks.shape[0] - 2)
    c = t.offset_coefficients[i]
    r = s - t.offset_breaks[i]
    u = s * t.u_per_s + (((c[0] * r + c[1]) * r + c[2]) * r + c[3])
    i = _last_at_most(t.curve_breaks, u, t.curve_breaks.shape[0] - 2)
    c = t.curve_coefficients[i]
    r = u - t.curve_breaks[i]
    x = ((c[0, 0] * r + c[1, 0]) * r + c[2, 0]) * r + c[3, 0]
    y = ((c[0, 1] * r + c[1, 1]) * r + c[2, 1]) * r + c[3, 1]
    dx, dy = (3 * c[0, 0] * r + 2 * c[1, 0]) * r + c[2, 0], (3 * c[0, 1] * r + 2 * c[1, 1]) * r + c[2, 1]
    ddx, ddy = 6 * c[0, 0] * r + 2 * c[1, 0], 6 * c[0, 1] * r + 2 * c[1, 1]
    speed = math.hypot(dx, dy)
    return x, y, dx / speed, dy / speed, (dx * ddy - dy * ddx) / speed**3


@_jit
def _widths1(t, s):
    """(w_left, w_right) at a wrapped s, linear between the knots."""
    kn = t.width_knots
    i = _last_at_most(kn, s, kn.shape[0] - 2)
    f = (s - kn[i]) / (kn[i + 1] - kn[i])
    return t.w_left[i] + f * (t.w_left[i + 1] - t.w_left[i]), t.w_right[i] + f * (t.w_right[i + 1] - t.w_right[i])


@_jit
def _project1(t, px, py, hint):
    """`Track.project` of one point with a hint: the nearest table point within the hint's window,
    then the safeguarded Newton steps. Returns the arc length s."""
    n = t.s_table.shape[0]
    h = t.length / n
    half = t.half_window
    j = round(_wrap(hint, t.length) / h)
    best, k = np.inf, 0
    for i in range(2 * half + 1):
        m = (j - half + i) % n
        dist = math.hypot(t.p_table[m, 0] - px, t.p_table[m, 1] - py)
        if dist < best:
            best, k = dist, i
    s = ((j - half + k) % n) * h
    for _ in range(12):
        x, y, tx, ty, kappa = _eval1(t, s)
        dx, dy = px - x, py - y
        along, lateral = tx * dx + ty * dy, tx * dy - ty * dx
        denom = 1.0 - kappa * lateral
        step = along / denom if denom > 0.1 else along
        step = min(max(step, -h), h)
        s = _wrap(s + step, t.length)
        if abs(step) < 1e-9:
            break
    return s


@_jit
def track_reference(t, px, py, hint, v_ref, dt, horizon):
    """`Track.reference` from the projection of (px, py) near `hint`: (horizon, 2)."""
    s0 = _project1(t, px, py, hint)
    out = np.empty((horizon, 2))
    for k in range(horizon):
        x, y, _, _, _ = _eval1(t, _wrap(s0 + (k + 1) * (v_ref * dt), t.length))
        out[k, 0], out[k, 1] = x, y
    return out


@_jit
def half_planes(t, positions, hint):
    """`Track.half_planes` of a trajectory of nominal positions from the car's arc length `hint`:
    the normals (H, 2), n_k . c_k and the half widths at the projections."""
    H = positions.shape[0]
    normal, centre = np.empty((H, 2)), np.empty(H)
    w_left, w_right = np.empty(H), np.empty(H)
    tx = ty = 0.0
    for k in range(H):
        px, py = positions[k, 0], positions[k, 1]
        if k > 0:  # the previous row's arc length plus its progress along the previous tangent
            hint += tx * (px - positions[k - 1, 0]) + ty * (py - positions[k - 1, 1])
        s = _project1(t, px, py, hint)
        x, y, tx, ty, _ = _eval1(t, s)
        normal[k, 0], normal[k, 1] = -ty, tx
        centre[k] = tx * y - ty * x
        w_left[k], w_right[k] = _widths1(t, s)
        hint = s
    return normal, centre, w_left, w_right


@_jit
def pursuit_inputs(t, state, hint, v_ref, dt, horizon, l_f, l_r, a_min, a_max, steer_min, steer_max):
    """`pilot.pursuit_inputs` from the car's arc length `hint`: (horizon, 2)."""
    x, y, theta, v = state[0], state[1], state[2], state[3]
    inputs = np.empty((horizon, 2))
    for k in range(horizon):
        hint = _project1(t, x, y, hint)
        tx, ty, _, _, _ = _eval1(t, _wrap(hint + (0.4 + 0.4 * max(v, 0.0)), t.length))
        a = min(max(2.0 * (v_ref - v), a_min), a_max)
        dx, dy = tx - x, ty - y
        eta = math.atan2(dy, dx) - theta
        l_d = max(math.hypot(dx, dy), 1e-6)
        alpha = min(max(math.atan(2.0 * (l_f + l_r) * math.sin(eta) / l_d), steer_min), steer_max)
        inputs[k, 0], inputs[k, 1] = a, alpha
        beta = math.atan(l_r / (l_f + l_r) * math.tan(alpha))
        turn = math.sin(beta) / l_r
        h = dt
        k1x, k1y, k1t = v * math.cos(theta + beta), v * math.sin(theta + beta), v * turn
        t2, v2 = theta + 0.5 * h * k1t, v + 0.5 * h * a
        k2x, k2y, k2t = v2 * math.cos(t2 + beta), v2 * math.sin(t2 + beta), v2 * turn
        t3 = theta + 0.5 * h * k2t
        k3x, k3y, k3t = v2 * math.cos(t3 + beta), v2 * math.sin(t3 + beta), v2 * turn
        t4, v4 = theta + h * k3t, v + h * a
        k4x, k4y, k4t = v4 * math.cos(t4 + beta), v4 * math.sin(t4 + beta), v4 * turn
        x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        y += h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
        theta += h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
        v = v + h * a
    return inputs


# The dense QP backend's assembly and certificate (`dense_qp.DenseQP.solve`, `DenseQP._kkt_ok`).

@_jit
def qp_assemble(W, w0, c, lb, ub, T, rho, G, h, A, bu, bl):
    """P = 2 W^T W and q = 2 W^T w0 + c; DAQP's rows A = [T; G] and bounds bu = [ub; rho; h],
    bl = [lb; -rho; -inf] written in place; and whether every number of the subproblem is finite."""
    nq, n = W.shape
    nt = T.shape[0]
    P, q = np.zeros((n, n)), np.zeros(n)
    for r in range(nq):  # each entry's own sum over r, in order, along W's rows
        for i in range(n):
            q[i] += W[r, i] * w0[r]
            for j in range(i + 1):
                P[i, j] += W[r, i] * W[r, j]
    finite = math.isfinite(rho)
    for i in range(n):
        q[i] = 2.0 * q[i] + c[i]
        for j in range(i + 1):
            P[i, j] = P[j, i] = 2.0 * P[i, j]
            finite = finite and math.isfinite(P[i, j])
        bu[i], bl[i] = ub[i], lb[i]
        finite = finite and math.isfinite(q[i]) and math.isfinite(ub[i]) and math.isfinite(lb[i])
    for r in range(nt + G.shape[0]):
        for j in range(n):
            A[r, j] = T[r, j] if r < nt else G[r - nt, j]
            finite = finite and math.isfinite(A[r, j])
        if r < nt:
            bu[n + r], bl[n + r] = rho, -rho
        else:
            bu[n + r] = h[r - nt]
            finite = finite and math.isfinite(bu[n + r])
    return P, q, finite


@_jit
def kkt_ok(P, q, A, x, lam, bu, bl, nt, tau, tol_p, tol_d):
    """`DenseQP._kkt_ok`: the KKT conditions of (x, lam) for the rows [I; A] with bounds bl <= . <= bu,
    the last rows' multipliers in [0, tau] (tol_d: relative to max(1, tau, |q|))."""
    n = x.shape[0]
    tol = 1.0
    for i in range(n):
        tol = max(tol, abs(q[i]))
    tol = tol_d * max(tol, tau)
    grad = np.empty(n)
    for i in range(n):
        s = q[i] + lam[i]
        for j in range(n):
            s += P[i, j] * x[j]
        grad[i] = s
    for r in range(n + A.shape[0]):
        if r < n:
            v = x[r]
        else:
            v = 0.0
            for j in range(n):
                v += A[r - n, j] * x[j]
                grad[j] += A[r - n, j] * lam[r]
        tol_u, tol_l = tol_p * (1.0 + abs(bu[r])), tol_p * (1.0 + abs(bl[r]))
        slack_u, slack_l = bu[r] - v, v - bl[r]
        if not (slack_u >= -tol_u and slack_l >= -tol_l):
            return False
        if (lam[r] > 0 and not slack_u <= tol_u) or (lam[r] < 0 and not slack_l <= tol_l):
            return False
        if r >= n + nt and not -tol <= lam[r] <= tau + tol:
            return False
    for i in range(n):
        if not abs(grad[i]) <= tol:
            return False
    return True


# The kernels' argument types, exactly as the controller passes them, so that each can be compiled on
# its own, before its first call (`compile_kernels`): in a second process while the cache is empty
# (`engine.compile_kernels`). A<n>: a writable C-contiguous float64 array of n dimensions, R<n>: a
# read-only one (the controller's constant maps). tests/control/test_engine.py checks that a plan after
# `compile_kernels` compiles nothing more, i.e. that these are the types of every call.
_F, _I, _B = types.float64, types.int64, types.boolean
_A1, _A2, _A3 = (types.Array(_F, n, "C") for n in (1, 2, 3))
_R1, _R2 = (types.Array(_F, n, "C", readonly=True) for n in (1, 2))


@functools.lru_cache(maxsize=1)
def signatures() -> dict:
    """Each top-level kernel's one signature, by name."""
    from ..track import Segment, Track

    track = numba.typeof(Track.from_segments([Segment(2 * math.pi, 1.0)], 0.5).kernel_arrays)
    return {
        "evaluate": (_A2, _A1, _F, _B, _R2, _A2, _A3, _A2, _A2, _I, _A2, _A1, _A1, _A2, _I, _F, _B, _A1, _A1, _A2,
                     _B, _A2, _A2, _A1, _A2, _A1, _A1, _F),
        "linear_model": (_A2, _A1, _A2, _A2, _A3, _A3, _A3, _A3, _A2, _A3, _A3, _A1, _A1, _R2, _A2, _A2, _I, _A2,
                         _A1, _R2, _R2, _R2, _I, _F, _B, _B, _R1, _R1, _A2, _A2, _A2, _A1, _A1),
        "qp_assemble": (_A2, _A1, _A1, _A1, _A1, _A2, _F, _A2, _A1, _A2, _A1, _A1),
        "kkt_ok": (_A2, _A1, _A2, _A1, _A1, _A1, _A1, _I, _F, _F, _F),
        "track_reference": (track, _F, _F, _F, _F, _F, _I),
        "half_planes": (track, _A2, _F),
        "pursuit_inputs": (track, _A1, _F, _F, _F, _I, _F, _F, _F, _F, _F, _F),
    }


def compile_kernels(names) -> None:
    """Compile the named kernels for their `signatures`, or load them from numba's cache."""
    for name in names:
        globals()[name].compile(signatures()[name])
