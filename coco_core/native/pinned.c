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
