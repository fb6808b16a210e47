/* The cart-pole's reach screen (coco_core.systems.cartpole.screen.ReachScreen): with the
 * contact modes pinned, every knot's state is affine in the cart forces and the perturbations
 * the verifier tolerates, x_t = E_t + G_t w; a row that no w in its box satisfies proves the
 * pinned problem infeasible. The same steps as the numpy reference (its sums may round in
 * another order: the two agree except within a rounding error of a row's tolerance).
 *
 * N steps; x0 (4); y (N, 4) int8 pinned binaries; M (4 modes, 4, 4) and c (4 modes, 4) the
 * closed-loop step x -> M x + c per mode (2 * left active + right active); bc (4) the cart
 * force's column, bw (2, 4) the wall forces' columns; a (2, 4), a0 the spring-damper force
 * a_j x + a0 per wall, g (2, 4), g0 the penetration g_j x + g0; box (4); rad_u the cart
 * forces' radius (about 0), tau the states' radius and tolerance, tau_f the forces' tolerance,
 * eps_f an active wall force's radius. No state outside the call (threads may share it).
 * Returns -1 (no row proves infeasibility) or the first failing row: 16 t + 2 j + kind at
 * knot t (kind 0 penetration, 1 pushing) and 16 t + 4 + i for the bound of state i. */
#include <math.h>
#include <stdint.h>
#include <string.h>

static double row_min(const double *h, const double *E, const double *G, const double *rad, int W,
                      int used) {
    double v = h[0] * E[0] + h[1] * E[1] + h[2] * E[2] + h[3] * E[3];
    for (int c = 0; c < used; c++) {
        double s = h[0] * G[c] + h[1] * G[W + c] + h[2] * G[2 * W + c] + h[3] * G[3 * W + c];
        v -= fabs(s) * rad[c];
    }
    return v;
}

int coco_cartpole_reach(int N, const double *x0, const int8_t *y, const double *M, const double *c,
                        const double *bc, const double *bw, const double *a, double a0, const double *g,
                        double g0, const double *box, double rad_u, double tau, double tau_f,
                        double eps_f) {
    if (N < 1 || N > 64) return -1;
    /* columns of w: the start's 4 slacks, then per step [cart force, 4 dynamics slacks, 2 wall
     * force slacks]; knot t depends on the first 4 + 7t only */
    int W = 7 * N + 4;
    double E[4], En[4], rad[7 * 64 + 4], h[4], G[4 * (7 * 64 + 4)];
    memset(G, 0, sizeof(double) * 4 * W);
    for (int i = 0; i < 4; i++) {
        E[i] = x0[i];
        G[i * W + i] = 1.0;
        rad[i] = tau;
    }
    for (int t = 0; t < N; t++) {
        const int8_t *yt = y + 4 * t;
        int used = 4 + 7 * t, base = used, mode = 0;
        rad[base] = rad_u;
        for (int q = 1; q < 5; q++) rad[base + q] = tau;
        for (int j = 0; j < 2; j++) {
            int pen = yt[2 * j] != 0, push = yt[2 * j + 1] != 0;
            /* penetration: pen -> -(g x + g0) <= tau, else g x + g0 <= tau */
            double sp = pen ? -1.0 : 1.0, sq = push ? -1.0 : 1.0;
            for (int i = 0; i < 4; i++) h[i] = sp * g[4 * j + i];
            if (row_min(h, E, G, rad, W, used) + sp * g0 > tau) return 16 * t + 2 * j;
            /* pushing: push -> -(a x + a0) <= tau_f, else a x + a0 <= tau_f */
            for (int i = 0; i < 4; i++) h[i] = sq * a[4 * j + i];
            if (row_min(h, E, G, rad, W, used) + sq * a0 > tau_f) return 16 * t + 2 * j + 1;
            rad[base + 5 + j] = pen && push ? eps_f : tau_f;
            mode = 2 * mode + (pen && push);
        }
        const double *Mm = M + 16 * mode, *cm = c + 4 * mode;
        for (int i = 0; i < 4; i++)
            En[i] = Mm[4 * i] * E[0] + Mm[4 * i + 1] * E[1] + Mm[4 * i + 2] * E[2] + Mm[4 * i + 3] * E[3] + cm[i];
        for (int col = 0; col < used; col++) {
            double g0c = G[col], g1c = G[W + col], g2c = G[2 * W + col], g3c = G[3 * W + col];
            for (int i = 0; i < 4; i++)
                G[i * W + col] = Mm[4 * i] * g0c + Mm[4 * i + 1] * g1c + Mm[4 * i + 2] * g2c + Mm[4 * i + 3] * g3c;
        }
        for (int i = 0; i < 4; i++) {
            E[i] = En[i];
            G[i * W + base] = bc[i];
            G[i * W + base + 1 + i] = 1.0;
            G[i * W + base + 5] = bw[i];
            G[i * W + base + 6] = bw[4 + i];
        }
        used += 7;
        /* the state box at knot t + 1: |x_i| <= box_i + tau */
        for (int i = 0; i < 4; i++) {
            double r = 0.0;
            for (int col = 0; col < used; col++) r += fabs(G[i * W + col]) * rad[col];
            if (fabs(E[i]) - r - box[i] > tau) return 16 * t + 4 + i;
        }
    }
    return -1;
}

/* The cart-pole's condensed pinned problem (coco_core.systems.cartpole.pinned.CondensedPinned):
 * with y pinned every wall force is the affine f_j = w_j x - w0_j (pushing wall, active) or
 * zero, so x_{t+1} = M_t x_t + Bd[:, 0] uc_t + c_t and x_t = L_t uc + h_t. The pinned problem is
 * then a QP in the N cart forces: min 0.5 uc'P uc + qv'uc subject to |uc| <= uc_max and the rows
 * a uc <= beta of [the state box up at knots 1..N (4 each), the box down, the sign rows of knots
 * 1..N-1 (4 each, y's order: penetration left, pushing left, penetration right, pushing
 * right)]. A row that every uc in its bounds satisfies (sum_k |a_k| uc_max <= beta - margin) is
 * implied by them and left out; the r rows kept fill the first r of K slots, K the smallest
 * of the pool's sizes that holds them, the rest 0 uc <= 1. Every sum is written out in the order
 * of the numpy reference (CondensedPinned.condense_reference), which builds bit-identical
 * arrays.
 *
 * theta = [x0 (4), xg (4)]; model = [Ad (4, 4) and Bd (4, 3) row-major, w (4, 4), w0 (4): the
 * four sign quantities w_q x - w0_q (penetration δ, spring-damper force κδ + νδ̇, per wall),
 * box (4), uc_max, q, r, tol, margin, n_pool, the pool's sizes (ascending, the last 12 N - 4)];
 * work = [L ((N+1), 4, N), h ((N+1), 4), P's upper triangle by columns (N (N+1) / 2), qv (N),
 * the rows' scratch (12 N - 4, N) and right-hand sides (12 N - 4), A's data in CSC order for
 * rows [uc <= uc_max, -uc <= uc_max, K slots] (N (K + 2), in room for the largest K), b
 * (2 N + K)]; info = [r, the pool
 * index of K]. Returns -1, or the first of step 0's rows (q, 0..3) or knot 0's box (4 + i) that
 * x0 breaks by more than tol (nothing else written then), or -2 for N < 1 (nothing written). */
int coco_cartpole_condense(int N, const double *theta, const int8_t *y, const double *model, double *work,
                           int *info) {
    if (N < 1) return -2; /* any horizon: nothing here is sized by N on the stack */
    const double *x0 = theta, *xg = theta + 4;
    const double *Ad = model, *Bd = model + 16, *w = model + 28, *w0 = model + 44, *box = model + 48;
    const double uc_max = model[52], q = model[53], r = model[54], tol = model[55], margin = model[56];
    const int n_pool = (int)model[57];
    const double *pool = model + 58;
    const int R = 12 * N - 4; /* the rows that may be kept */
    double *L = work, *h = L + (N + 1) * 4 * N, *Pd = h + 4 * (N + 1), *qv = Pd + N * (N + 1) / 2;
    double *Rs = qv + N, *Rb = Rs + R * N, *Aq = Rb + R;
    for (int k = 0; k < 4; k++) {
        const double *wk = w + 4 * k;
        double v = wk[0] * x0[0] + wk[1] * x0[1] + wk[2] * x0[2] + wk[3] * x0[3] - w0[k];
        if ((y[k] ? -v : v) > tol) return k;
    }
    for (int i = 0; i < 4; i++)
        if (fabs(x0[i]) - box[i] > tol) return 4 + i;
    const int S = 4 * N; /* one knot's block of L */
    memset(L, 0, sizeof(double) * (size_t)(N + 1) * S);
    for (int i = 0; i < 4; i++) h[i] = x0[i];
    for (int t = 0; t < N; t++) {
        double M[16], c[4] = {0.0, 0.0, 0.0, 0.0};
        for (int e = 0; e < 16; e++) M[e] = Ad[e];
        for (int j = 0; j < 2; j++) {
            if (!(y[4 * t + 2 * j] && y[4 * t + 2 * j + 1])) continue;
            const double *g = w + 4 * (2 * j + 1);
            for (int a = 0; a < 4; a++) {
                double bj = Bd[3 * a + 1 + j];
                for (int e = 0; e < 4; e++) M[4 * a + e] = M[4 * a + e] + bj * g[e];
                c[a] = c[a] - bj * w0[2 * j + 1];
            }
        }
        const double *Lt = L + t * S, *ht = h + 4 * t;
        double *Ln = L + (t + 1) * S;
        for (int a = 0; a < 4; a++) {
            const double *m = M + 4 * a;
            for (int k = 0; k < t; k++)
                Ln[a * N + k] = m[0] * Lt[k] + m[1] * Lt[N + k] + m[2] * Lt[2 * N + k] + m[3] * Lt[3 * N + k];
            Ln[a * N + t] = Bd[3 * a];
            h[4 * (t + 1) + a] = m[0] * ht[0] + m[1] * ht[1] + m[2] * ht[2] + m[3] * ht[3] + c[a];
        }
    }
    /* P = 2 (q sum_t L_t'L_t + r I), upper triangle by columns */
    int p = 0;
    for (int col = 0; col < N; col++) {
        for (int a = 0; a <= col; a++) {
            double s = 0.0;
            for (int t = col + 1; t <= N; t++)
                for (int i = 0; i < 4; i++) s = s + L[t * S + i * N + a] * L[t * S + i * N + col];
            double v = q * s;
            if (a == col) v = v + r;
            Pd[p++] = 2.0 * v;
        }
    }
    /* qv = 2 q sum_t L_t'(h_t - xg) */
    for (int a = 0; a < N; a++) {
        double s = 0.0;
        for (int t = a + 1; t <= N; t++)
            for (int i = 0; i < 4; i++) s = s + L[t * S + i * N + a] * (h[4 * t + i] - xg[i]);
        qv[a] = 2.0 * (q * s);
    }
    /* every row a uc <= beta (a_k = 0 for k >= t), in order; then the ones kept */
    int row = 0;
    for (int side = 0; side < 2; side++)
        for (int t = 1; t <= N; t++)
            for (int i = 0; i < 4; i++, row++) {
                double *a = Rs + row * N;
                for (int k = 0; k < N; k++) a[k] = k < t ? (side ? -L[t * S + i * N + k] : L[t * S + i * N + k]) : 0.0;
                Rb[row] = side ? box[i] + h[4 * t + i] : box[i] - h[4 * t + i];
            }
    for (int t = 1; t < N; t++) {
        const double *Lt = L + t * S, *ht = h + 4 * t;
        for (int e = 0; e < 4; e++, row++) {
            const double *we = w + 4 * e;
            double *a = Rs + row * N;
            for (int k = 0; k < N; k++) {
                double v = we[0] * Lt[k] + we[1] * Lt[N + k] + we[2] * Lt[2 * N + k] + we[3] * Lt[3 * N + k];
                a[k] = k >= t ? 0.0 : y[4 * t + e] ? -v : v;
            }
            double v = w0[e] - (we[0] * ht[0] + we[1] * ht[1] + we[2] * ht[2] + we[3] * ht[3]);
            Rb[row] = y[4 * t + e] ? -v : v;
        }
    }
    int kept = 0;
    for (row = 0; row < R; row++) {
        const double *a = Rs + row * N;
        double s = 0.0;
        for (int k = 0; k < N; k++) s = s + fabs(a[k]);
        if (s * uc_max > Rb[row] - margin) {
            if (kept != row) {
                memmove(Rs + kept * N, a, sizeof(double) * N);
                Rb[kept] = Rb[row];
            }
            kept++;
        }
    }
    int j = 0;
    while (j < n_pool - 1 && pool[j] < kept) j++;
    const int K = (int)pool[j];
    double *b = Aq + N * ((int)pool[n_pool - 1] + 2);
    for (int k = 0; k < N; k++) {
        double *col = Aq + k * (K + 2);
        col[0] = 1.0;
        col[1] = -1.0;
        for (int s = 0; s < K; s++) col[2 + s] = s < kept ? Rs[s * N + k] : 0.0;
    }
    for (int k = 0; k < 2 * N; k++) b[k] = uc_max;
    for (int s = 0; s < K; s++) b[2 * N + s] = s < kept ? Rb[s] : 1.0;
    info[0] = kept;
    info[1] = j;
    return -1;
}

/* The full point of a condensed solution: z = [x_0..x_N (4 each), u_0..u_{N-1} (3 each)] from x0
 * and the cart forces uc (N), the wall forces f_j = w_j x_t - w0_j where wall j is active at
 * step t (penetrating and pushing), else 0, and x_{t+1} = Ad x_t + Bd u_t (theta and model as
 * for coco_cartpole_condense; z has 4 (N + 1) + 3 N entries). Returns the cost
 * q sum_t |x_t - xg|^2 + r sum_t uc_t^2 (the order of CondensedPinned.expand_reference). */
double coco_cartpole_expand(int N, const double *theta, const int8_t *y, const double *uc, const double *model,
                            double *z) {
    const double *x0 = theta, *xg = theta + 4;
    const double *Ad = model, *Bd = model + 16, *w = model + 28, *w0 = model + 44;
    const double q = model[53], r = model[54];
    double *u0 = z + 4 * (N + 1);
    for (int i = 0; i < 4; i++) z[i] = x0[i];
    for (int t = 0; t < N; t++) {
        const double *x = z + 4 * t;
        double *u = u0 + 3 * t;
        u[0] = uc[t];
        for (int j = 0; j < 2; j++) {
            const double *g = w + 4 * (2 * j + 1);
            u[1 + j] = y[4 * t + 2 * j] && y[4 * t + 2 * j + 1]
                           ? g[0] * x[0] + g[1] * x[1] + g[2] * x[2] + g[3] * x[3] - w0[2 * j + 1]
                           : 0.0;
        }
        for (int a = 0; a < 4; a++) {
            const double *m = Ad + 4 * a, *bb = Bd + 3 * a;
            z[4 * (t + 1) + a] =
                m[0] * x[0] + m[1] * x[1] + m[2] * x[2] + m[3] * x[3] + bb[0] * u[0] + bb[1] * u[1] + bb[2] * u[2];
        }
    }
    double s = 0.0, su = 0.0;
    for (int t = 0; t <= N; t++)
        for (int i = 0; i < 4; i++) {
            double d = z[4 * t + i] - xg[i];
            s = s + d * d;
        }
    for (int t = 0; t < N; t++) su = su + uc[t] * uc[t];
    return q * s + r * su;
}
