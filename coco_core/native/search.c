/* compatible_first's best-first search (coco_core.online.candidates.compatible_first)
 * over bit masks, compiled: the same nodes, bounds, tie order and node limit, so it yields the
 * same rank vectors in the same order as the Python search.
 *
 * n obstacles, k <= 63 choices each in decreasing score; scores (n, k), -inf where unusable;
 * bits (n, k, n): bits[(j k + a) n + o] = obstacle o's choices that clash with choice a of
 * obstacle j; usable (n): each obstacle's usable choices. A node is a partial assignment of
 * obstacles 0..j-1 with the masks of choices still allowed for j..n-1; its key is minus
 * (its score so far + each remaining obstacle's best allowed choice). */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef struct {
    int n, k;
    long long max_nodes, iters;
    double deadline; /* CLOCK_MONOTONIC seconds: Python's time.perf_counter on Linux */
    double *scores;
    uint64_t *bits;
    /* node pool: key, tie, g, depth, then ranks (n bytes) and masks (n words) per node */
    size_t cap, used, *free_list, n_free;
    double *key, *g;
    uint64_t *tie, next_tie;
    int *depth;
    uint8_t *ranks;
    uint64_t *masks;
    size_t *heap, len;
    uint64_t *scratch; /* a kid's masks while it is checked (n words) */
} search_t;

static int lowest(uint64_t m) { return __builtin_ctzll(m); }

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int before(const search_t *s, size_t a, size_t b) {
    return s->key[a] < s->key[b] || (s->key[a] == s->key[b] && s->tie[a] < s->tie[b]);
}

static void sift_up(search_t *s, size_t i) {
    size_t *h = s->heap, x = h[i];
    while (i) {
        size_t p = (i - 1) / 2;
        if (!before(s, x, h[p])) break;
        h[i] = h[p];
        i = p;
    }
    h[i] = x;
}

static void sift_down(search_t *s, size_t i) {
    size_t *h = s->heap, x = h[i], n = s->len;
    for (;;) {
        size_t c = 2 * i + 1;
        if (c >= n) break;
        if (c + 1 < n && before(s, h[c + 1], h[c])) c++;
        if (!before(s, h[c], x)) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = x;
}

/* a free node index, growing the pool when none is left; (size_t)-1 when out of memory */
static size_t take(search_t *s) {
    if (s->n_free) return s->free_list[--s->n_free];
    if (s->used == s->cap) {
        size_t cap = s->cap ? 2 * s->cap : 64, n = (size_t)s->n;
        void *p[8];
        if (!(p[0] = realloc(s->key, cap * sizeof(double)))) return (size_t)-1;
        s->key = p[0];
        if (!(p[1] = realloc(s->g, cap * sizeof(double)))) return (size_t)-1;
        s->g = p[1];
        if (!(p[2] = realloc(s->tie, cap * sizeof(uint64_t)))) return (size_t)-1;
        s->tie = p[2];
        if (!(p[3] = realloc(s->depth, cap * sizeof(int)))) return (size_t)-1;
        s->depth = p[3];
        if (!(p[4] = realloc(s->ranks, cap * n + 1))) return (size_t)-1;
        s->ranks = p[4];
        if (!(p[5] = realloc(s->masks, cap * n * sizeof(uint64_t) + 8))) return (size_t)-1;
        s->masks = p[5];
        if (!(p[6] = realloc(s->heap, cap * sizeof(size_t)))) return (size_t)-1;
        s->heap = p[6];
        if (!(p[7] = realloc(s->free_list, cap * sizeof(size_t)))) return (size_t)-1;
        s->free_list = p[7];
        s->cap = cap;
    }
    return s->used++;
}

void coco_search_free(search_t *s) {
    if (!s) return;
    free(s->scores);
    free(s->bits);
    free(s->key);
    free(s->g);
    free(s->tie);
    free(s->depth);
    free(s->ranks);
    free(s->masks);
    free(s->heap);
    free(s->free_list);
    free(s->scratch);
    free(s);
}

/* Arc consistency on masks (n), as online._arc_consistent: 0, or -1 when an obstacle is left
 * with no choice. */
static int arc_consistent(int n, int k, const uint64_t *bits, uint64_t *masks) {
    int changed = 1;
    while (changed) {
        changed = 0;
        for (int o = 0; o < n; o++) {
            uint64_t m = masks[o], keep = masks[o];
            while (m) {
                uint64_t low = m & (~m + 1);
                m ^= low;
                const uint64_t *row = bits + ((size_t)o * k + lowest(low)) * n;
                for (int p = 0; p < n; p++)
                    if (p != o && !(masks[p] & ~row[p])) {
                        keep ^= low;
                        break;
                    }
            }
            if (keep != masks[o]) {
                if (!keep) return -1;
                masks[o] = keep;
                changed = 1;
            }
        }
    }
    return 0;
}

/* A search, or NULL when out of memory or k > 63; *empty = 1 when no combination exists
 * (the search then yields nothing). */
search_t *coco_search_new(int n, int k, const double *scores, const uint64_t *bits,
                          const uint64_t *usable, long long max_nodes, double deadline,
                          int *empty) {
    *empty = 0;
    if (n < 1 || k < 1 || k > 63) return NULL;
    search_t *s = calloc(1, sizeof(search_t));
    if (!s) return NULL;
    s->n = n;
    s->k = k;
    s->max_nodes = max_nodes;
    s->deadline = deadline;
    s->next_tie = 1;
    s->scores = malloc(sizeof(double) * n * k);
    s->bits = malloc(sizeof(uint64_t) * (size_t)n * k * n);
    s->scratch = malloc(sizeof(uint64_t) * n);
    uint64_t *masks = malloc(sizeof(uint64_t) * n);
    size_t root = (size_t)-1;
    if (s->scores && s->bits && s->scratch && masks) root = take(s);
    if (root == (size_t)-1) {
        free(masks);
        coco_search_free(s);
        return NULL;
    }
    memcpy(s->scores, scores, sizeof(double) * n * k);
    memcpy(s->bits, bits, sizeof(uint64_t) * (size_t)n * k * n);
    memcpy(masks, usable, sizeof(uint64_t) * n);
    if (arc_consistent(n, k, s->bits, masks)) {
        *empty = 1;
        s->n_free = 0;
        s->used = 0;
        free(masks);
        return s;
    }
    double total = 0.0;
    for (int o = 0; o < n; o++) total += scores[(size_t)o * k];
    s->key[root] = -total;
    s->tie[root] = 0;
    s->g[root] = 0.0;
    s->depth[root] = 0;
    memcpy(s->masks + root * n, masks, sizeof(uint64_t) * n);
    free(masks);
    s->heap[0] = root;
    s->len = 1;
    return s;
}

/* The next clash-free rank vector into ranks (n): 1, or 0 when none is left (the node limit,
 * the deadline or the end), or -1 when out of memory. */
int coco_search_next(search_t *s, int32_t *ranks) {
    int n = s->n, k = s->k;
    while (s->iters < s->max_nodes) {
        if (!s->len || now() > s->deadline) return 0;
        s->iters++;
        size_t node = s->heap[0];
        s->heap[0] = s->heap[--s->len];
        if (s->len) sift_down(s, 0);
        int j = s->depth[node];
        uint8_t *nr = s->ranks + node * n;
        if (j == n) {
            for (int o = 0; o < n; o++) ranks[o] = nr[o];
            s->free_list[s->n_free++] = node;
            return 1;
        }
        const uint64_t *allowed = s->masks + node * n;
        uint64_t mine = allowed[j];
        double g = s->g[node];
        while (mine) {
            uint64_t low = mine & (~mine + 1);
            mine ^= low;
            int a = lowest(low);
            const uint64_t *row = s->bits + ((size_t)j * k + a) * n;
            double rest = 0.0;
            int o;
            uint64_t *buf = s->scratch;
            for (o = j + 1; o < n; o++) {
                uint64_t m = allowed[o] & ~row[o];
                if (!m) break;
                buf[o - j - 1] = m;
                rest += s->scores[(size_t)o * k + lowest(m)];
            }
            if (o == n) {
                size_t c = take(s);
                if (c == (size_t)-1) return -1;
                allowed = s->masks + node * n; /* the pool may have moved */
                nr = s->ranks + node * n;
                double g_kid = g + s->scores[(size_t)j * k + a];
                s->key[c] = -(g_kid + rest);
                s->tie[c] = s->next_tie++;
                s->g[c] = g_kid;
                s->depth[c] = j + 1;
                uint8_t *cr = s->ranks + c * n;
                memcpy(cr, nr, j);
                cr[j] = (uint8_t)a;
                uint64_t *cm = s->masks + c * n;
                memcpy(cm + j + 1, buf, sizeof(uint64_t) * (n - j - 1));
                s->heap[s->len++] = c;
                sift_up(s, s->len - 1);
            }
        }
        s->free_list[s->n_free++] = node;
    }
    return 0;
}
