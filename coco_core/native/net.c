/* The free-flyer CNN's forward pass on one scene, the "fused" engine of
 * coco_core.learn.numpy_engine.NumpyMirror, in one call: the 2x2 stride-2 convolutions fused
 * per output patch (no feature map is written out), then the ReLU head, over weights read once
 * from one contiguous float32 arena, then the log-softmax (with an exp and a log of its own,
 * below). Every output of a layer is 0, plus its inputs' products in ascending input order,
 * each product and each sum rounded to float32, then plus its bias; the ReLU is v < 0 ? 0 : v
 * (a NaN stays NaN, as in np.maximum). No FMA contraction and no reassociation
 * (-ffp-contract=off, no -ffast-math; the loops vectorise across outputs only), so every
 * machine and both clones below give the numbers of the numpy twin (NumpyMirror.
 * fused_log_probs with native=False) bit for bit; they differ from the default engine's
 * (OpenBLAS's sums, numpy's exp and log) in the last bits. Compiled by coco_core.native. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define MAX_CONV 4
#define MAX_CH 64
/* 8 floats, loaded and stored at any alignment (SSE2 pairs in the default clone, AVX ymm in
 * the avx2 one: the same per-lane multiplies and adds either way) */
typedef float v8 __attribute__((vector_size(32), aligned(4)));

/* out[c] = relu(b[c] + sum_k x[k] w[k, c]) for c < n_out, k < n_in (w row-major) */
static inline __attribute__((always_inline)) void dense_relu(const float *x, int n_in,
                                                              const float *w, const float *b,
                                                              int n_out, float *out) {
    if (n_out == 16) { /* the paper net's conv width: both halves in registers */
        v8 a0 = {0}, a1 = {0};
        for (int k = 0; k < n_in; k++) {
            float xk = x[k];
            const float *wk = w + (size_t)k * 16;
            a0 += xk * *(const v8 *)wk;
            a1 += xk * *(const v8 *)(wk + 8);
        }
        a0 += *(const v8 *)b;
        a1 += *(const v8 *)(b + 8);
        for (int c = 0; c < 8; c++) {
            out[c] = a0[c] < 0.0f ? 0.0f : a0[c];
            out[c + 8] = a1[c] < 0.0f ? 0.0f : a1[c];
        }
        return;
    }
    float acc[MAX_CH];
    for (int c = 0; c < n_out; c++) acc[c] = 0.0f;
    for (int k = 0; k < n_in; k++) {
        float xk = x[k];
        const float *wk = w + (size_t)k * n_out;
        for (int c = 0; c < n_out; c++) acc[c] += xk * wk[c];
    }
    for (int c = 0; c < n_out; c++) {
        float v = acc[c] + b[c];
        out[c] = v < 0.0f ? 0.0f : v;
    }
}

/* dense_relu on 4 consecutive input rows (x: 4 x n_in) into 4 consecutive output rows: four
 * patches at once, so that the adds of one output do not wait on each other's latency */
static inline __attribute__((always_inline)) void dense_relu4(const float *x, int n_in,
                                                               const float *w, const float *b,
                                                               int n_out, float *out) {
    if (n_out != 16) {
        for (int q = 0; q < 4; q++) dense_relu(x + q * n_in, n_in, w, b, n_out, out + q * n_out);
        return;
    }
    v8 a[8] = {{0}};
    for (int k = 0; k < n_in; k++) {
        const float *wk = w + (size_t)k * 16;
        v8 w0 = *(const v8 *)wk, w1 = *(const v8 *)(wk + 8);
        for (int q = 0; q < 4; q++) {
            float xk = x[q * n_in + k];
            a[2 * q] += xk * w0;
            a[2 * q + 1] += xk * w1;
        }
    }
    v8 b0 = *(const v8 *)b, b1 = *(const v8 *)(b + 8);
    for (int q = 0; q < 4; q++) {
        v8 lo = a[2 * q] + b0, hi = a[2 * q + 1] + b1;
        for (int c = 0; c < 8; c++) {
            out[16 * q + c] = lo[c] < 0.0f ? 0.0f : lo[c];
            out[16 * q + 8 + c] = hi[c] < 0.0f ? 0.0f : hi[c];
        }
    }
}

/* rows (n, n_in) @ W (n_in, n_out) + b, ReLU unless last. W blocked by eight outputs: block i
 * the (n_in, 8) columns 8i..8i+7 row-major, one after the other, then the last n_out % 8
 * columns as (n_in, n_out % 8), so each block is one contiguous pass; eight rows and eight
 * outputs at a time in registers, each output summed over k ascending */
static inline __attribute__((always_inline)) void head_layer(int n, const float *in, int n_in,
                                                              const float *w, const float *b,
                                                              int n_out, int relu, float *out) {
    int c8 = n_out - n_out % 8, tail = n_out % 8;
    const float *wt = w + (size_t)c8 * n_in;
    for (int r0 = 0; r0 < n; r0 += 8) {
        int nr = n - r0 < 8 ? n - r0 : 8;
        const float *x = in + (size_t)r0 * n_in;
        for (int c = 0; c < c8; c += 8) {
            const float *wb = w + (size_t)c * n_in;
            v8 acc[8] = {{0}};
            if (nr == 8) {
                for (int k = 0; k < n_in; k++) {
                    v8 wk = *(const v8 *)(wb + 8 * k);
                    for (int r = 0; r < 8; r++) acc[r] += x[(size_t)r * n_in + k] * wk;
                }
            } else {
                for (int k = 0; k < n_in; k++) {
                    v8 wk = *(const v8 *)(wb + 8 * k);
                    for (int r = 0; r < nr; r++) acc[r] += x[(size_t)r * n_in + k] * wk;
                }
            }
            v8 bc = *(const v8 *)(b + c);
            for (int r = 0; r < nr; r++) {
                v8 v = acc[r] + bc;
                float *o = out + (size_t)(r0 + r) * n_out + c;
                for (int j = 0; j < 8; j++) o[j] = relu && v[j] < 0.0f ? 0.0f : v[j];
            }
        }
        for (int c = 0; c < tail; c++)
            for (int r = 0; r < nr; r++) {
                float acc = 0.0f;
                for (int k = 0; k < n_in; k++) acc += x[(size_t)r * n_in + k] * wt[(size_t)k * tail + c];
                float v = acc + b[c8 + c];
                out[(size_t)(r0 + r) * n_out + c8 + c] = relu && v < 0.0f ? 0.0f : v;
            }
    }
}

/* The log-softmax's exp and log from float32 multiplications, additions and one division, each
 * rounded as written (the numpy twin, numpy_engine._ordered_log_softmax, does the same
 * operations; a libm's or numpy's exp would each round in its own way). The constants are
 * float32 values written exactly. exp: x = k ln2 + r, k = rint(x log2e), r by a two-part ln2,
 * e^r by its Taylor polynomial to r^7 (Horner), times 2^k from its bits; for -87 < x <= 0,
 * where the result is a normal float32. log: s = m 2^e with m in [sqrt(1/2), sqrt(2)), log m
 * = 2 atanh((m - 1) / (m + 1)) by its series to the 11th power; for finite s >= 1. */
static const float LOG2E = 0x1.715476p+0f, LN2_HI = 0x1.62e4p-1f, LN2_LO = 0x1.7f7d1cp-20f;
static const float E2 = 0x1p-1f, E3 = 0x1.555556p-3f, E4 = 0x1.555556p-5f, E5 = 0x1.111112p-7f;
static const float E6 = 0x1.6c16c2p-10f, E7 = 0x1.a01a02p-13f;
static const float L3 = 0x1.555556p-1f, L5 = 0x1.99999ap-2f, L7 = 0x1.24924ap-2f, L9 = 0x1.c71c72p-3f;
static const float L11 = 0x1.745d18p-3f, SQRT_HALF = 0x1.6a09e6p-1f, FLOOR = -87.0f;

static inline float exp_ordered(float x) {
    float kf = rintf(x * LOG2E);
    float r = (x - kf * LN2_HI) - kf * LN2_LO;
    float p = E7;
    p = p * r + E6;
    p = p * r + E5;
    p = p * r + E4;
    p = p * r + E3;
    p = p * r + E2;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    union {
        uint32_t u;
        float f;
    } scale = {(uint32_t)((int)kf + 127) << 23};
    return p * scale.f;
}

static inline float log_ordered(float s) {
    int e;
    float m = frexpf(s, &e);
    if (m < SQRT_HALF) {
        m = m + m;
        e -= 1;
    }
    float f = (m - 1.0f) / (m + 1.0f), u = f * f;
    float q = L11;
    q = q * u + L9;
    q = q * u + L7;
    q = q * u + L5;
    q = q * u + L3;
    q = q * u + 2.0f;
    float ef = (float)e;
    return ef * LN2_HI + (ef * LN2_LO + f * q);
}

/* Each row's log-softmax in place: minus its max, then minus the log of the sum (column order)
 * of exp over the shifted values above -87 (the others, below 2e-38 beside the max's 1, count
 * 0); a row with a NaN or an infinity becomes all NaN (the online solver reports it). */
static void log_softmax_rows(int n, int n_out, float *out) {
    for (int r = 0; r < n; r++) {
        float *o = out + (size_t)r * n_out, m = o[0];
        int finite = 1;
        for (int c = 0; c < n_out; c++) {
            finite &= isfinite(o[c]) != 0;
            m = o[c] > m ? o[c] : m;
        }
        if (!finite) {
            for (int c = 0; c < n_out; c++) o[c] = NAN;
            continue;
        }
        float s = 0.0f;
        for (int c = 0; c < n_out; c++) {
            o[c] -= m;
            if (o[c] > FLOOR) s += exp_ordered(o[c]);
        }
        float ls = log_ordered(s);
        for (int c = 0; c < n_out; c++) o[c] -= ls;
    }
}

void coco_render_planes(const double *boxes, int n, const double *edges_x, int w, double scale_x,
                        const double *edges_y, int h, double scale_y, float *rows, float *cols,
                        float *total);
void coco_box_planes(const float *r, const float *c, const float *total, int h, int w, float *query,
                     float *blue);

/* Where the first layer's inputs come from: render_patches' output, or the scene itself
 * (rendered here as render.c does, value for value: the same float32 products and clips) */
typedef struct {
    const float *pixels;  /* (n, p1, 8), or NULL: render */
    const double *boxes;  /* (n, 4) */
    const double *edges_x, *edges_y;
    int w, h;
    double scale_x, scale_y;
    const int32_t *order; /* (p1 * 8) into [blue plane, query plane] */
} Source;

static int forward(int n, const Source *src, int p1, const float *extra, int n_extra, int n_conv,
                   const int *conv_out, int n_head, const int *dims, const float *arena, float *work,
                   float *out, int logits);

/* n obstacles; pixels (n, p1, 8) float32 (render_patches' layout), p1 = 4^(n_conv - 1) * the
 * last conv layer's patches; extra (n, n_extra) float32; arena: per conv layer W (K, C)
 * row-major then b (C), then per head layer W (dims[i], dims[i + 1]) blocked as head_layer
 * reads it, then b; work: n * (dims[0] + 2 * the widest hidden layer) floats; out (n,
 * dims[n_head]) float32 log-probabilities (logits: the logits, no log-softmax). Returns 0, or -1
 * on shapes this code does not take (its buffers hold MAX_CH channels). */
int coco_net_forward(int n, const float *pixels, int p1, const float *extra, int n_extra, int n_conv,
                     const int *conv_out, int n_head, const int *dims, const float *arena, float *work,
                     float *out, int logits) {
    Source src = {pixels, 0, 0, 0, 0, 0, 0.0, 0.0, 0};
    return forward(n, &src, p1, extra, n_extra, n_conv, conv_out, n_head, dims, arena, work, out, logits);
}

/* coco_net_forward on the scene's boxes (n, 4), rendered on the way (render_patches' grid:
 * edges_x (w + 1), edges_y (h + 1), order (p1 * 8) into [blue plane, query plane]): one box's
 * two planes at a time, so no image of every box is written out; work holds n (h + w) + 3 h w
 * floats more, after coco_net_forward's. The same numbers as coco_net_forward on
 * coco_render_patches' output. */
int coco_net_forward_scene(int n, const double *boxes, const double *edges_x, int w, double scale_x,
                           const double *edges_y, int h, double scale_y, const int32_t *order, int p1,
                           const float *extra, int n_extra, int n_conv, const int *conv_out, int n_head,
                           const int *dims, const float *arena, float *work, float *out, int logits) {
    Source src = {0, boxes, edges_x, edges_y, w, h, scale_x, scale_y, order};
    return forward(n, &src, p1, extra, n_extra, n_conv, conv_out, n_head, dims, arena, work, out, logits);
}

__attribute__((target_clones("avx2", "default"))) static int forward(
    int n, const Source *src, int p1, const float *extra, int n_extra, int n_conv,
    const int *conv_out, int n_head, const int *dims, const float *arena, float *work, float *out,
    int logits) {
    if (n_conv < 1 || n_conv > MAX_CONV || n_head < 1) return -1;
    const float *conv_w[MAX_CONV], *conv_b[MAX_CONV];
    if (p1 < 1) return -1;
    const float *a = arena;
    int k_in = 8, top = p1;
    for (int l = 0; l < n_conv; l++) {
        if (conv_out[l] < 1 || conv_out[l] > MAX_CH) return -1;
        conv_w[l] = a;
        a += (size_t)k_in * conv_out[l];
        conv_b[l] = a;
        a += conv_out[l];
        k_in = 4 * conv_out[l];
        if (l) {
            if (top % 4) return -1;
            top /= 4;
        }
    }
    /* the buffers below hold four top patches' first layer */
    if (top < 1 || p1 % top || 4 * (p1 / top) * conv_out[0] > 4096) return -1;
    int c_top = conv_out[n_conv - 1], n_feat = top * c_top, widest = 0;
    if (dims[0] != n_feat + n_extra) return -1;
    for (int i = 1; i < n_head; i++) widest = dims[i] > widest ? dims[i] : widest;
    float *feats = work, *h0 = work + (size_t)n * dims[0], *h1 = h0 + (size_t)n * widest;
    float *rows = h1 + (size_t)n * widest, *cols = 0, *total = 0, *planes = 0;
    if (!src->pixels) {
        /* render_patches' layout: h w / 4 patches of 8 values, four top patches' in `rendered` */
        if (4 * p1 != src->w * src->h || 32 * (p1 / top) > 4 * 64 * 8) return -1;
        cols = rows + (size_t)n * src->h;
        total = cols + (size_t)n * src->w;
        planes = total + (size_t)src->w * src->h;
        coco_render_planes(src->boxes, n, src->edges_x, src->w, src->scale_x, src->edges_y, src->h,
                           src->scale_y, rows, cols, total);
    }
    int per_top = p1 / top;           /* first-layer patches under one top patch */
    int group = top % 4 ? 1 : 4;      /* top patches computed together (4: every layer x4) */
    for (int j = 0; j < n; j++) {
        const float *pix = src->pixels ? src->pixels + (size_t)j * p1 * 8 : 0;
        if (!pix) { /* this box's [blue plane, query plane], as render.c computes them */
            int h = src->h, w = src->w;
            coco_box_planes(rows + (size_t)j * h, cols + (size_t)j * w, total, h, w, planes + h * w, planes);
        }
        float *f = feats + (size_t)j * dims[0];
        for (int t = 0; t < top; t += group) {
            /* the layers under top patches t..t + group - 1, bottom up: layer l's patches
             * (4 per patch of layer l + 1, contiguous), 4 at a time where they come in fours */
            float bufs[2][4096];
            int cnt = group * per_top, c_prev = conv_out[0];
            float *cur = bufs[0], *nxt = bufs[1];
            const float *x = pix ? pix + (size_t)8 * t * per_top : 0;
            float rendered[4 * 64 * 8];
            if (!pix) { /* render.c's pixels of these patches: query, then blue */
                const int32_t *ord = src->order + (size_t)8 * t * per_top;
                for (int i = 0; i < 8 * cnt; i++) rendered[i] = planes[ord[i]];
                x = rendered;
            }
            int q = 0;
            for (; q + 4 <= cnt; q += 4) dense_relu4(x + 8 * q, 8, conv_w[0], conv_b[0], c_prev, cur + q * c_prev);
            for (; q < cnt; q++) dense_relu(x + 8 * q, 8, conv_w[0], conv_b[0], c_prev, cur + q * c_prev);
            for (int l = 1; l < n_conv; l++) {
                int k_l = 4 * c_prev, c_l = conv_out[l];
                cnt /= 4;
                for (q = 0; q + 4 <= cnt; q += 4)
                    dense_relu4(cur + q * k_l, k_l, conv_w[l], conv_b[l], c_l, nxt + q * c_l);
                for (; q < cnt; q++) dense_relu(cur + q * k_l, k_l, conv_w[l], conv_b[l], c_l, nxt + q * c_l);
                c_prev = c_l;
                float *tmp = cur;
                cur = nxt;
                nxt = tmp;
            }
            for (int c = 0; c < group * c_top; c++) f[(size_t)t * c_top + c] = cur[c];
        }
        for (int e = 0; e < n_extra; e++) f[n_feat + e] = extra[(size_t)j * n_extra + e];
    }
    const float *in = feats;
    for (int i = 0; i < n_head; i++) {
        const float *w = a, *b = a + (size_t)dims[i] * dims[i + 1];
        a = b + dims[i + 1];
        int last = i + 1 == n_head;
        float *dst = last ? out : (i % 2 ? h1 : h0);
        head_layer(n, in, dims[i], w, b, dims[i + 1], !last, dst);
        in = dst;
    }
    if (!logits) log_softmax_rows(n, dims[n_head], out);
    return 0;
}
