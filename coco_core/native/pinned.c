/* Everything the condensed pinned solve does before Clarabel
 * (coco_core.systems.free_flyer.pinned.PinnedProblem.solve with the condensed problem), in one
 * pass: the position screen of the whole candidate (PositionScreen.infeasible), the check for
 * both faces of an axis enforced, each face row's right-hand side h + M y, the tightest row per
 * (step, face), the path-safe start check, and the condensed problem's position bounds. The
 * same float64 operations in the same order as the numpy path (no -ffast-math), so the
 * verdicts and bounds are equal.
 *
 * y (n_box, N, 4) pinned binaries (1 = relaxed face), h, m (n_box, 4) the face rows' offset and
 * big-M; face_sign (4), face_axis (4); x0 (2) the start's position. Screen (skipped when
 * screen_boxes is NULL): screen_boxes (n_box, 4) as the screen sees them, reach_lo, reach_hi
 * (N, 2), slack (N, N). Condensed: p_max (2), f_pos (N, 2); out: b_up, b_lo (N, 2).
 * Returns 0 (bounds written), 1 the position screen rejects, 2 both faces of an axis are
 * enforced (compact rows only), 3 the start breaks a face enforced on segment 0 (path-safe),
 * 4 a non-finite y (nothing written: the caller takes the numpy path). */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

int coco_pinned_prepare(int n_box, int N, const double *y, const double *h, const double *m,
                        int compact, int path, double start_tol, const double *face_sign,
                        const int64_t *face_axis, const double *x0, const double *screen_boxes,
                        const double *reach_lo, const double *reach_hi, const double *slack,
                        const double *p_max, const double *f_pos, double *b_up, double *b_lo) {
    if (N < 1 || N > 64) return 4;
    size_t cells = (size_t)n_box * N * 4;
    for (size_t q = 0; q < cells; q++)
        if (!isfinite(y[q])) return 4;
    if (screen_boxes) {
        /* PositionScreen.infeasible: per knot and axis the tightest enforced bound */
        double hi[128], lo[128];
        for (int q = 0; q < 2 * N; q++) {
            hi[q] = INFINITY;
            lo[q] = -INFINITY;
        }
        for (int b = 0; b < n_box; b++) {
            const double *yb = y + (size_t)b * N * 4, *box = screen_boxes + 4 * b;
            if (path) { /* the start already breaks a face held on segment 0 */
                for (int f = 0; f < 4; f++)
                    if (yb[f] < 0.5 &&
                        face_sign[f] * x0[face_axis[f]] > face_sign[f] * box[f] + start_tol)
                        return 1;
            }
            for (int t = 0; t < N; t++)
                for (int a = 0; a < 2; a++) {
                    /* a face held on segment t holds at knots t and t + 1 (path-safe) */
                    int up = yb[4 * t + 2 * a] < 0.5, low = yb[4 * t + 2 * a + 1] < 0.5;
                    if (path && t + 1 < N) {
                        up |= yb[4 * (t + 1) + 2 * a] < 0.5;
                        low |= yb[4 * (t + 1) + 2 * a + 1] < 0.5;
                    }
                    if (up && box[2 * a] < hi[2 * t + a]) hi[2 * t + a] = box[2 * a];
                    if (low && box[2 * a + 1] > lo[2 * t + a]) lo[2 * t + a] = box[2 * a + 1];
                }
        }
        for (int q = 0; q < 2 * N; q++) {
            hi[q] = hi[q] < reach_hi[q] ? hi[q] : reach_hi[q];
            lo[q] = lo[q] > reach_lo[q] ? lo[q] : reach_lo[q];
        }
        for (int u = 0; u < N; u++)
            for (int v = 0; v < N; v++)
                for (int a = 0; a < 2; a++)
                    if (lo[2 * u + a] - hi[2 * v + a] > slack[u * N + v]) return 1;
    }
    if (compact) {
        for (size_t q = 0; q < cells; q += 2)
            if (y[q] < 0.5 && y[q + 1] < 0.5) return 2;
    }
    /* the tightest row per (step, face): min over boxes of h + M y */
    double cap[256];
    for (int q = 0; q < 4 * N; q++) cap[q] = INFINITY;
    for (int b = 0; b < n_box; b++) {
        const double *yb = y + (size_t)b * N * 4, *hb = h + 4 * b, *mb = m + 4 * b;
        for (int t = 0; t < N; t++)
            for (int f = 0; f < 4; f++) {
                double r = hb[f] + mb[f] * yb[4 * t + f];
                if (r < cap[4 * t + f]) cap[4 * t + f] = r;
            }
    }
    if (path) {
        for (int f = 0; f < 4; f++)
            if (face_sign[f] * x0[face_axis[f]] > cap[f] + start_tol) return 3;
        for (int t = 0; t + 1 < N; t++) /* knot t + 1: segments t and t + 1 */
            for (int f = 0; f < 4; f++)
                if (cap[4 * (t + 1) + f] < cap[4 * t + f]) cap[4 * t + f] = cap[4 * (t + 1) + f];
    }
    for (int t = 0; t < N; t++)
        for (int a = 0; a < 2; a++) {
            double c_up = cap[4 * t + 2 * a], c_lo = cap[4 * t + 2 * a + 1];
            c_up = c_up < p_max[a] ? c_up : p_max[a];
            c_lo = c_lo < 0.0 ? c_lo : 0.0;
            b_up[2 * t + a] = c_up - f_pos[2 * t + a];
            b_lo[2 * t + a] = f_pos[2 * t + a] + c_lo;
        }
    return 0;
}

/* Everything PinnedProblem.load does for the condensed problem with the position screen, but
 * the two OpenBLAS products (the linear cost Sq2 @ dx and the constant's dots, left to numpy
 * so their sums stay OpenBLAS's), in one pass: the face table (problem.face_table), the
 * compact-rows flag, the knots' free response f = F x0 (summed over the 4 states in order, as
 * OpenBLAS's gemv does), dx = f - xg per knot, q * dx, d0 = x0 - xg and q_diag * d0, the
 * velocity rows' bounds and the terminal rest rows, and the position screen's reach
 * (PositionScreen.load: velocities clipped, their cumulative mean times dt, clipped to the
 * table) and pushed-out boxes. The same float64 operations in the same order as numpy.
 *
 * boxes (n_box, 4), x0 (4), xg (4); c: face_sign (4), p_far (4), path_margin, tight (1: the
 * tight big-M, else big_m), big_m, reach (4), push (4), v_lo (4), v_hi (4), p_lo (4), p_hi (4),
 * half_dt, vel_max, rest (1: v_N = 0 rows), q_diag (4), q_tile (4 N); F (4 N, 4) row-major;
 * dv (N + 1, 4). Out: h, m (n_box, 4); f (4 N); dx, qdx (4 N); d0q (8: d0, q_diag * d0); b: the
 * condensed rows' bounds, the zero rows at 0 and the velocity rows at b_up_v, b_lo_v (N, 2);
 * f_pos (N, 2), x0_pos (2), screen_boxes (n_box, 4), reach_lo, reach_hi (N, 2).
 * Returns 1 when every face's row can be compact (h + m >= reach - 1e-9), else 0. */
int coco_pinned_load(int n_box, int N, const double *boxes, const double *x0, const double *xg,
                     const double *c, const double *F, const double *dv, double *h, double *m,
                     double *f, double *dx, double *qdx, double *d0q, double *b, int b_up_v,
                     int b_lo_v, double *f_pos, double *x0_pos, double *screen_boxes,
                     double *reach_lo, double *reach_hi) {
    const double *sign = c, *p_far = c + 4, *reach = c + 11, *push = c + 15, *v_lo = c + 19;
    const double *v_hi = c + 23, *p_lo = c + 27, *p_hi = c + 31, *q_diag = c + 38, *q_tile = c + 42;
    double margin = c[8], big_m = c[10], half_dt = c[35], vmax = c[36];
    int tight = c[9] != 0.0, rest = c[37] != 0.0, compact = 1;
    for (int j = 0; j < n_box; j++)
        for (int q = 0; q < 4; q++) {
            double hq = sign[q] * boxes[4 * j + q] - margin, mq = big_m;
            if (tight) {
                mq = sign[q] * p_far[q] - hq;
                mq = mq > 1e-3 ? mq : 1e-3;
            }
            h[4 * j + q] = hq;
            m[4 * j + q] = mq;
            if (!(hq + mq >= reach[q] - 1e-9)) compact = 0;
            screen_boxes[4 * j + q] = boxes[4 * j + q] + push[q];
        }
    for (int i = 0; i < 4 * N; i++) {
        const double *row = F + 4 * i;
        double acc = 0.0;
        for (int k = 0; k < 4; k++) acc = acc + row[k] * x0[k];
        f[i] = acc;
        dx[i] = acc - xg[i % 4];
        qdx[i] = q_tile[i] * dx[i];
    }
    for (int k = 0; k < 4; k++) {
        d0q[k] = x0[k] - xg[k];
        d0q[4 + k] = q_diag[k] * d0q[k];
    }
    for (int t = 0; t < N; t++)
        for (int a = 0; a < 2; a++) {
            double fv = f[4 * t + 2 + a];
            b[b_up_v + 2 * t + a] = vmax - fv;
            b[b_lo_v + 2 * t + a] = fv + vmax;
            f_pos[2 * t + a] = f[4 * t + a];
        }
    if (rest) {
        b[0] = -f[4 * N - 2];
        b[1] = -f[4 * N - 1];
    }
    x0_pos[0] = x0[0];
    x0_pos[1] = x0[1];
    /* the screen's reach, columns [hi x, hi y, lo x, lo y] */
    static const int vel[4] = {2, 3, 2, 3}, pos[4] = {0, 1, 0, 1};
    for (int q = 0; q < 4; q++) {
        double prev = 0.0, run = 0.0;
        for (int t = 0; t <= N; t++) {
            double v = x0[vel[q]] + dv[4 * t + q];
            v = v > v_lo[q] ? v : v_lo[q];
            v = v < v_hi[q] ? v : v_hi[q];
            if (t) {
                double step = half_dt * (prev + v);
                run = t == 1 ? step : run + step;
                double p = run + x0[pos[q]];
                p = p > p_lo[q] ? p : p_lo[q];
                p = p < p_hi[q] ? p : p_hi[q];
                (q < 2 ? reach_hi : reach_lo)[2 * (t - 1) + q % 2] = p;
            }
            prev = v;
        }
    }
    return compact;
}
