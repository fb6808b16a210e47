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
