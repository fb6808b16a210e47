/* The free-flyer's position screen (coco_core.systems.free_flyer.pinned.PositionScreen) for
 * single-box strategies of a dictionary, in one pass: rejects_classes (each strategy alone)
 * and closure + conflicts (the pairwise clash table). The same float64 operations in the same
 * order as the numpy path, so the verdicts are equal bit for bit (no -ffast-math).
 *
 * Layouts (row-major): reach_lo, reach_hi (N, 2), the reach at knots 1..N; slack, travel
 * (N, N); boxes (n_obs, 4) as the screen sees them (pushed out when path-safe); up, low
 * (2, N, C) uint8, a dictionary class's enforced upper (faces 0, 2) and lower (faces 1, 3)
 * bounds per axis and knot; seg0 (C, 4) uint8, the faces a class holds on segment 0, and
 * breaks (n_obs, 4) uint8, the faces of a box the start already breaks (both NULL but for the
 * path-safe problem): a strategy holding one of those has lo = +inf. Strategy i is box
 * rows[i], class cls[i]. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

static int is_broken(const uint8_t *seg0, const uint8_t *breaks, int64_t row, int64_t c) {
    if (!seg0) return 0;
    for (int f = 0; f < 4; f++)
        if (seg0[4 * c + f] && breaks[4 * row + f]) return 1;
    return 0;
}

static void intervals(int N, const double *reach_lo, const double *reach_hi, const double *box,
                      const uint8_t *up, const uint8_t *low, int C, int64_t c, int broken,
                      double *lo, double *hi) {
    /* lo, hi (N, 2) of one strategy: the reach cut by its enforced faces */
    int nan_box = isnan(box[0]) || isnan(box[1]) || isnan(box[2]) || isnan(box[3]);
    for (int a = 0; a < 2; a++) {
        for (int t = 0; t < N; t++) {
            size_t at = ((size_t)a * N + t) * C + c;
            double h = up[at] ? box[2 * a] : INFINITY;
            double l = low[at] ? box[2 * a + 1] : -INFINITY;
            double rh = reach_hi[2 * t + a], rl = reach_lo[2 * t + a];
            if (nan_box) { /* np.minimum / np.maximum: a NaN propagates (the reach is finite) */
                h = (h < rh || isnan(h)) ? h : rh;
                l = (l > rl || isnan(l)) ? l : rl;
            } else {
                h = h < rh ? h : rh;
                l = l > rl ? l : rl;
            }
            hi[2 * t + a] = h;
            lo[2 * t + a] = broken ? INFINITY : l;
        }
    }
}

/* 0 when every strategy names a box < n_obs and a class < C, else -1 (nothing is read). */
static int check(int n_obs, int C, int M, const int64_t *rows, const int64_t *cls) {
    for (int i = 0; i < M; i++)
        if (rows[i] < 0 || rows[i] >= n_obs || cls[i] < 0 || cls[i] >= C) return -1;
    return 0;
}

/* fail (M): True where strategy i cannot hold alone (PositionScreen.rejects_classes).
 * Returns 0, or -1 for an index out of range. */
int coco_screen_rejects(int N, const double *reach_lo, const double *reach_hi,
                        const double *slack, const double *boxes, int n_obs, const uint8_t *up,
                        const uint8_t *low, int C, const uint8_t *seg0,
                        const uint8_t *breaks, int M, const int64_t *rows, const int64_t *cls, uint8_t *fail) {
    double lo[64], hi[64]; /* N <= 32 (checked by the caller) */
    if (N > 32 || check(n_obs, C, M, rows, cls)) return -1;
    for (int i = 0; i < M; i++) {
        intervals(N, reach_lo, reach_hi, boxes + 4 * rows[i], up, low, C, cls[i],
                  is_broken(seg0, breaks, rows[i], cls[i]), lo, hi);
        int bad = 0;
        for (int a = 0; a < 2 && !bad; a++)
            for (int u = 0; u < N && !bad; u++)
                for (int v = 0; v < N; v++)
                    if (lo[2 * u + a] - hi[2 * v + a] > slack[u * N + v]) {
                        bad = 1;
                        break;
                    }
        fail[i] = (uint8_t)bad;
    }
    return 0;
}

/* The pairwise table of M = n_obs * k strategies (obstacle-major, k each): intervals closed
 * under travel (PositionScreen.closure), then clash (M, M) uint8 as PositionScreen.conflicts
 * gives it but with each obstacle's own k x k block zeroed, and alone (M): the diagonal (the
 * strategy fails alone). work: 4 * (M + 1) * N doubles. Returns 0, or -1 for an index out of
 * range or M not a multiple of k. */
int coco_screen_clash(int N, const double *reach_lo, const double *reach_hi,
                      const double *travel, double eps, const double *boxes, int n_obs,
                      const uint8_t *up, const uint8_t *low, int C, const uint8_t *seg0,
                      const uint8_t *breaks, int M, int k, const int64_t *rows, const int64_t *cls, double *work,
                      uint8_t *clash, uint8_t *alone) {
    int W = 2 * N;
    if (k < 1 || M % k || check(n_obs, C, M, rows, cls)) return -1;
    double *clo = work, *chi = work + (size_t)M * W, *lo = chi + (size_t)M * W, *hi = lo + W;
    for (int i = 0; i < M; i++) {
        intervals(N, reach_lo, reach_hi, boxes + 4 * rows[i], up, low, C, cls[i],
                  is_broken(seg0, breaks, rows[i], cls[i]), lo, hi);
        double *ol = clo + (size_t)i * W, *oh = chi + (size_t)i * W;
        for (int t = 0; t < N; t++)
            for (int a = 0; a < 2; a++) {
                /* max over u of lo_u - travel(t, u); min over v of hi_v + travel(t, v) */
                double ml = -INFINITY, mh = INFINITY;
                for (int u = 0; u < N; u++) {
                    double d = lo[2 * u + a] - travel[t * N + u];
                    double e = hi[2 * u + a] + travel[t * N + u];
                    ml = (d > ml || isnan(d)) ? d : ml;
                    mh = (e < mh || isnan(e)) ? e : mh;
                }
                ol[2 * t + a] = ml;
                oh[2 * t + a] = mh;
            }
    }
    /* hi + eps once per strategy: the comparison numpy makes */
    for (size_t q = 0; q < (size_t)M * W; q++) chi[q] += eps;
    for (int i = 0; i < M; i++) {
        const double *li = clo + (size_t)i * W, *hi_i = chi + (size_t)i * W;
        int self = 0;
        for (int q = 0; q < W; q++)
            if (li[q] > hi_i[q]) {
                self = 1;
                break;
            }
        alone[i] = (uint8_t)self;
        clash[(size_t)i * M + i] = 0;
        int oi = i / k;
        for (int j = i + 1; j < M; j++) {
            uint8_t c = 0;
            if (j / k != oi) {
                const double *lj = clo + (size_t)j * W, *hj = chi + (size_t)j * W;
                for (int q = 0; q < W; q++)
                    if (li[q] > hj[q] || lj[q] > hi_i[q]) {
                        c = 1;
                        break;
                    }
            }
            clash[(size_t)i * M + j] = clash[(size_t)j * M + i] = c;
        }
    }
    return 0;
}
