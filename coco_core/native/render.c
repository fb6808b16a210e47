/* The free-flyer's query images in conv-patch order (coco_core.systems.free_flyer.render.
 * render_patches), in one pass: the same float64 coverages cast to float32, the same float32
 * products, sums and clips, in the same order, so the result equals the numpy path's bit for
 * bit. Compiled by coco_core.native (gcc, no -ffast-math: no reassociation). */
#include <stdint.h>
#include <stdlib.h>

static void coverage(const double *boxes, int n, int lo_col, const double *edges, int cells,
                     double scale, float *out) {
    for (int j = 0; j < n; j++) {
        double lo = boxes[4 * j + lo_col], hi = boxes[4 * j + lo_col + 1];
        for (int i = 0; i < cells; i++) {
            double a = hi < edges[i + 1] ? hi : edges[i + 1];
            double b = lo > edges[i] ? lo : edges[i];
            double ov = a - b;
            ov = ov > 0.0 ? ov : 0.0;
            out[j * cells + i] = (float)(ov * scale);
        }
    }
}

/* The coverages every pixel is made of: rows (n, h) and cols (n, w), the share of each cell
 * row / column inside each box, and total (h, w), every box's coverage summed in box order.
 * Pixel (y, x) of box j: query = rows[j, y] * cols[j, x], blue = max(min(total - query,
 * 1 - query), 0) (coco_blue_query). Also read by net.c, which renders as it convolves. */
void coco_render_planes(const double *boxes, int n, const double *edges_x, int w, double scale_x,
                        const double *edges_y, int h, double scale_y, float *rows, float *cols,
                        float *total) {
    int hw = h * w;
    coverage(boxes, n, 2, edges_y, h, scale_y, rows);
    coverage(boxes, n, 0, edges_x, w, scale_x, cols);
    for (int p = 0; p < hw; p++) total[p] = 0.0f;
    for (int j = 0; j < n; j++) {
        const float *r = rows + (size_t)j * h, *c = cols + (size_t)j * w;
        for (int y = 0; y < h; y++) {
            float ry = r[y];
            float *t = total + y * w;
            for (int x = 0; x < w; x++) t[x] += ry * c[x];
        }
    }
}

/* One box's planes from its coverages r (h) and c (w) and the total (h, w): query (h, w) and
 * blue (h, w), as coco_render_planes says. Also called by net.c. */
void coco_box_planes(const float *r, const float *c, const float *total, int h, int w, float *query,
                     float *blue) {
    for (int y = 0; y < h; y++) {
        float ry = r[y];
        const float *t = total + y * w;
        float *q = query + y * w, *b = blue + y * w;
        for (int x = 0; x < w; x++) {
            float qv = ry * c[x];
            float bv = t[x] - qv, room = 1.0f - qv;
            bv = bv < room ? bv : room;
            q[x] = qv;
            b[x] = bv > 0.0f ? bv : 0.0f;
        }
    }
}

/* boxes (n, 4) [x_min, x_max, y_min, y_max]; edges_x (w + 1), edges_y (h + 1); order (n_out)
 * int32: where value t of each row is read in [blue plane, query plane] (2 h w, row-major);
 * out (n, n_out) float32. Returns 0, or -1 when memory runs out. */
int coco_render_patches(const double *boxes, int n, const double *edges_x, int w, double scale_x,
                        const double *edges_y, int h, double scale_y, const int32_t *order,
                        int n_out, float *out) {
    int hw = h * w;
    float *rows = malloc(sizeof(float) * ((size_t)n * h + (size_t)n * w + 3 * (size_t)hw));
    if (!rows) return -1;
    float *cols = rows + (size_t)n * h, *total = cols + (size_t)n * w, *planes = total + hw;
    float *blue = planes, *query = planes + hw;
    coco_render_planes(boxes, n, edges_x, w, scale_x, edges_y, h, scale_y, rows, cols, total);
    for (int j = 0; j < n; j++) {
        coco_box_planes(rows + (size_t)j * h, cols + (size_t)j * w, total, h, w, query, blue);
        float *o = out + (size_t)j * n_out;
        for (int t = 0; t < n_out; t++) o[t] = planes[order[t]];
    }
    free(rows);
    return 0;
}
