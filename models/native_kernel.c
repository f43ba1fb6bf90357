/* OLUC cascade inference kernel, loaded through ctypes by models/native.py (issue 19).
 *
 * Generic: the networks come as data (a program of layer sizes and activations, and one float32 weight array), so
 * one build serves every model. Rows are taken in blocks of OLUC_BLOCK; inside a block each unit's values for all
 * rows lie side by side (OLUC_NV SIMD vectors), so every multiply-add of a layer is OLUC_NV vector operations across
 * the rows and only the real (per-member) weights are used: no block-diagonal zeros. The input scaling and the outputs (p(LoS), the
 * class ranges, sigmas, the routed range and the mixture) are computed in double, the networks in float, as the
 * numpy path does.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

/* The SIMD width in floats. A GNU vector wider than the target's registers is not always split into registers:
   without AVX-512, gcc turns each comparison of a 16-float vector (ReLU's mask, exp's clamps) into 16 scalar
   compares and moves, which made the kernel slower than numpy on AVX2 machines. So the vector is the target's own
   width, and a block of rows is OLUC_NV of them. -DOLUC_VW=4, 8 or 16 forces a width (the tests build each). */
#if defined(OLUC_VW)
#elif defined(__AVX512F__)
#define OLUC_VW 16
#elif defined(__AVX__)
#define OLUC_VW 8
#else
#define OLUC_VW 4  /* SSE2, NEON and others (gcc lowers it to scalars where there is no SIMD at all) */
#endif
#define OLUC_BLOCK 16  /* rows per block: each weight loaded once per block */
#if OLUC_VW != 4 && OLUC_VW != 8 && OLUC_VW != 16
#error "OLUC_VW must be 4, 8 or 16"
#endif
#define OLUC_NV (OLUC_BLOCK / OLUC_VW)
/* units computed side by side in the block loop: enough independent multiply-add chains to fill the pipeline,
   few enough that their OLUC_NV vectors each stay in registers (AVX2 and SSE have 16 vector registers, NEON 32) */
#define OLUC_UNITS (OLUC_NV >= 4 ? 2 : 4)
#define OLUC_ONE_MAXV (32 / OLUC_VW)  /* the one-row path keeps layers of up to 32 units in registers */
#define OLUC_MAXW 128
#define OLUC_MAXF 8
#define OLUC_NHEAD 5
#define OLUC_NOUT 9
#define OLUC_PAD 32  /* spare floats the caller appends to the weights (the one-row path reads a vector past) */

enum { ACT_SIGMOID = 0, ACT_RELU = 1, ACT_TANH = 2 };
enum { FEAT_RANGE = 0, FEAT_RSS = 1, FEAT_FPPL = 2, FEAT_PM = 3 };

typedef struct {
    const int32_t *prog;   /* n_nets, then per net: L, head, dims[L + 1], acts[L - 1] */
    const float *weights;  /* per net, per layer: W (n_in x n_out, row per input), then b (n_out) */
    const double *mean;    /* (n_feat,) */
    const double *std;     /* (n_feat,) */
    const double *head_offset;  /* (5,): added to each head's sum */
    const int32_t *feat_code;   /* (n_feat,): which raw value each feature is (FEAT_*) */
    int32_t n_feat;
    int32_t range_col;     /* the feature column holding range_m */
    int32_t bias_los, bias_nlos;  /* 1: the regressor predicts the bias (range = raw - y) */
    double p_threshold;
} oluc_model;

/* GNU C vectors (gcc, clang) of one register: one value per row of a block, OLUC_NV of them per block. */
typedef float oluc_vf __attribute__((vector_size(OLUC_VW * 4)));
typedef int32_t oluc_vi __attribute__((vector_size(OLUC_VW * 4)));

/* exp, branch-free on a vector (Cephes' polynomial, about 1 ulp). The argument is clamped to where the result
   stays a normal float; callers only need the limits 0 and large there. */
static inline oluc_vf oluc_vexpf(oluc_vf x)
{
    const oluc_vf lo = x * 0.0f - 87.0f, hi = x * 0.0f + 88.0f;
    oluc_vf n, r, z, y, t;
    oluc_vi ni, e;
    x = (oluc_vf)(((oluc_vi)x & (x >= lo)) | ((oluc_vi)lo & (x < lo)));  /* max(x, lo), NaN-free inputs */
    x = (oluc_vf)(((oluc_vi)x & (x <= hi)) | ((oluc_vi)hi & (x > hi)));
    t = x * 1.44269504088896341f + 0.5f;
    ni = __builtin_convertvector(t, oluc_vi);           /* truncates toward zero */
    ni += (oluc_vi)(__builtin_convertvector(ni, oluc_vf) > t);  /* -1 where that rounded up: floor */
    n = __builtin_convertvector(ni, oluc_vf);
    r = x - n * 0.693359375f;
    r = r + n * 2.12194440e-4f;
    z = r * r;
    y = ((((1.9875691500e-4f * r + 1.3981999507e-3f) * r + 8.3334519073e-3f) * r + 4.1665795894e-2f) * r
         + 1.6666665459e-1f) * r + 5.0000001201e-1f;
    y = y * z + r + 1.0f;
    e = (ni + 127) << 23;
    return y * (oluc_vf)e;
}

static inline oluc_vf oluc_vactivate(int act, oluc_vf a)
{
    if (act == ACT_RELU) return (oluc_vf)((oluc_vi)a & (a > 0.0f));
    if (act == ACT_SIGMOID) return 1.0f / (1.0f + oluc_vexpf(-a));
    return 1.0f - 2.0f / (oluc_vexpf(2.0f * a) + 1.0f);  /* tanh */
}

/* One network of the program (see oluc_model.prog): its layer count, the head its output adds to, its widths
   dims[0 .. n_layers] and its hidden layers' activations acts[0 .. n_layers - 2]. */
typedef struct {
    int n_layers, head;
    const int32_t *dims, *acts;
} oluc_net;

/* The network the program holds at p; *next: where the following one starts. */
static inline oluc_net oluc_net_at(const int32_t *p, const int32_t **next)
{
    oluc_net net;
    net.n_layers = p[0];
    net.head = p[1];
    net.dims = p + 2;
    net.acts = p + 3 + p[0];
    *next = p + 2 + (p[0] + 1) + (p[0] - 1);
    return net;
}

/* The weights after a layer of n_in inputs and n_out units: its W (n_in x n_out, row per input), then b. */
static inline const float *oluc_after_layer(const float *w, int n_in, int n_out)
{
    return w + n_out * n_in + n_out;
}

/* One value per row of a block: OLUC_NV vectors. */
typedef struct {
    oluc_vf v[OLUC_NV];
} oluc_vb;

/* Units j .. j + units - 1 (units <= OLUC_UNITS) of a layer on a block (w: W, n_in x n_out, row per input; b: the
   biases): activated into dst, or for the output layer (out != NULL) added to *out. Inlined with a constant
   ``units``, the loops over units and vectors unroll and the sums stay in registers. */
static inline void oluc_units_block(const float *w, const float *b, int n_in, int n_out, int j, const int units,
                                    int act, const oluc_vb *src, oluc_vb *dst, oluc_vb *out)
{
    oluc_vf a[OLUC_UNITS][OLUC_NV];
    int i, u, v;
    for (u = 0; u < units; ++u)
        for (v = 0; v < OLUC_NV; ++v) a[u][v] = src[0].v[v] * w[j + u] + b[j + u];
    for (i = 1; i < n_in; ++i) {
        const float *wi = w + i * n_out + j;
        for (u = 0; u < units; ++u)
            for (v = 0; v < OLUC_NV; ++v) a[u][v] += src[i].v[v] * wi[u];
    }
    for (u = 0; u < units; ++u)
        for (v = 0; v < OLUC_NV; ++v) {
            if (out != NULL) out->v[v] += a[u][v];
            else dst[j + u].v[v] = oluc_vactivate(act, a[u][v]);
        }
}

/* All networks on one block of rows, z[f] the standardised feature f; acc[h] += each network's output. */
static void oluc_nets_block(const oluc_model *m, const oluc_vb *z, oluc_vb *acc)
{
    oluc_vb h[2][OLUC_MAXW];
    const int32_t *p = m->prog + 1;
    const float *w = m->weights;
    int k, l, j;
    for (k = 0; k < m->prog[0]; ++k) {
        const oluc_net net = oluc_net_at(p, &p);
        const oluc_vb *src = z;
        for (l = 0; l < net.n_layers; ++l) {
            const int n_in = net.dims[l], n_out = net.dims[l + 1], act = net.acts[l];
            const float *b = w + n_out * n_in;
            oluc_vb *dst = h[l & 1], *out = l == net.n_layers - 1 ? acc + net.head : NULL;
            /* a layer's last units in groups of two and one: a group's chains of multiply-adds are independent,
               one unit alone waits on its own chain's latency */
            for (j = 0; j + OLUC_UNITS <= n_out; j += OLUC_UNITS)
                oluc_units_block(w, b, n_in, n_out, j, OLUC_UNITS, act, src, dst, out);
            for (; j + 2 <= n_out; j += 2) oluc_units_block(w, b, n_in, n_out, j, 2, act, src, dst, out);
            for (; j < n_out; ++j) oluc_units_block(w, b, n_in, n_out, j, 1, act, src, dst, out);
            w = oluc_after_layer(w, n_in, n_out);
            src = dst;
        }
    }
}

/* The output unit of one row (a layer of one unit): four partial sums, so that four multiply-add chains run at
   once instead of one of n_in. */
static inline float oluc_output_one(const float *restrict w, const float *restrict src, int n_in)
{
    float s0 = w[n_in], s1 = 0.0f, s2 = 0.0f, s3 = 0.0f;
    int i;
    for (i = 0; i + 4 <= n_in; i += 4) {
        s0 += src[i] * w[i];
        s1 += src[i + 1] * w[i + 1];
        s2 += src[i + 2] * w[i + 2];
        s3 += src[i + 3] * w[i + 3];
    }
    for (; i < n_in; ++i) s0 += src[i] * w[i];
    return (s0 + s1) + (s2 + s3);
}

/* One hidden layer of one row, before its activation: the loops run over the layer's units, which vectorise,
   instead of a dot product each, the even and the odd inputs in two sums (two chains of multiply-adds). Up to
   OLUC_ONE_MAXV vectors of units stay in registers; their lanes past n_out read the following weights (the weight
   array has OLUC_PAD spare floats at its end) and are never used. */
static inline void oluc_dense_one(const float *restrict w, const float *restrict src, int n_in, int n_out,
                                  float *restrict dst)
{
    const float *restrict b = w + n_out * n_in;
    const int nv = (n_out + OLUC_VW - 1) / OLUC_VW;
    int i, j, v;
    if (nv <= OLUC_ONE_MAXV) {
        oluc_vf a[OLUC_ONE_MAXV], c[OLUC_ONE_MAXV], wv;
        for (v = 0; v < OLUC_ONE_MAXV; ++v) {
            a[v] = c[v] = wv = (oluc_vf){0.0f};
            if (v < nv) memcpy(&a[v], b + v * OLUC_VW, sizeof wv);
        }
        /* constant loop counts (the guards inside) so that they unroll and a, c stay in registers */
        for (i = 0; i + 2 <= n_in; i += 2) {
            const float s0 = src[i], s1 = src[i + 1];
            for (v = 0; v < OLUC_ONE_MAXV; ++v) {
                if (v < nv) {
                    memcpy(&wv, w + i * n_out + v * OLUC_VW, sizeof wv);
                    a[v] += s0 * wv;
                    memcpy(&wv, w + (i + 1) * n_out + v * OLUC_VW, sizeof wv);
                    c[v] += s1 * wv;
                }
            }
        }
        if (i < n_in) {
            for (v = 0; v < OLUC_ONE_MAXV; ++v) {
                if (v < nv) {
                    memcpy(&wv, w + i * n_out + v * OLUC_VW, sizeof wv);
                    a[v] += src[i] * wv;
                }
            }
        }
        for (v = 0; v < OLUC_ONE_MAXV; ++v) {
            if (v < nv) {
                a[v] += c[v];
                memcpy(dst + v * OLUC_VW, &a[v], sizeof wv);
            }
        }
        return;
    }
    for (j = 0; j < n_out; ++j) dst[j] = b[j];
    for (i = 0; i < n_in; ++i) {
        const float s = src[i];
        const float *restrict wi = w + i * n_out;
        for (j = 0; j < n_out; ++j) dst[j] += s * wi[j];
    }
}

static void oluc_nets_one(const oluc_model *m, const float *z, double *acc)
{
    /* spare floats: the layers and activations run a whole vector at a time past a layer's last unit */
    float h[2][OLUC_MAXW + OLUC_PAD];
    oluc_vf v;
    const int32_t *p = m->prog + 1;
    const float *w = m->weights;
    int k, l, j;
    memset(h, 0, sizeof h);
    for (k = 0; k < m->prog[0]; ++k) {
        const oluc_net net = oluc_net_at(p, &p);
        const float *src = z;
        for (l = 0; l < net.n_layers; ++l) {
            const int n_in = net.dims[l], n_out = net.dims[l + 1];
            float *dst = h[l & 1];
            if (l == net.n_layers - 1) {
                /* the kernel's heads have one output (NativeCascade checks) */
                acc[net.head] += (double)oluc_output_one(w, src, n_in);
            } else {
                oluc_dense_one(w, src, n_in, n_out, dst);
                for (j = 0; j < n_out; j += OLUC_VW) {
                    memcpy(&v, dst + j, sizeof v);
                    v = oluc_vactivate(net.acts[l], v);
                    memcpy(dst + j, &v, sizeof v);
                }
            }
            w = oluc_after_layer(w, n_in, n_out);
            src = dst;
        }
    }
}

/* The nine outputs of one row from its five head sums: p_los, range/sigma LoS, NLoS, routed, mixture. */
static void oluc_finish(const oluc_model *m, const double *acc5, double raw_range, double *o)
{
    double p, r_l, r_n, s_l, s_n, q, d;
    p = 1.0 / (1.0 + exp(acc5[0]));  /* sigmoid(-logit); exp overflowing to inf gives 0 */
    r_l = m->bias_los ? raw_range - acc5[1] : acc5[1];
    r_n = m->bias_nlos ? raw_range - acc5[2] : acc5[2];
    s_l = exp(acc5[3]);
    s_n = exp(acc5[4]);
    o[0] = p;
    o[1] = r_l;
    o[2] = s_l;
    o[3] = r_n;
    o[4] = s_n;
    if (p >= m->p_threshold) { o[5] = r_l; o[6] = s_l; }
    else { o[5] = r_n; o[6] = s_n; }
    q = 1.0 - p;
    d = r_l - r_n;
    o[7] = p * d + r_n;
    o[8] = sqrt(d * d * p * q + s_l * s_l * p + s_n * s_n * q);
}

/* Every row of x (n x n_feat, row-major, raw features in model order) -> out (9 x n, one row per output). A row
   with a non-finite feature gives NaN outputs. Returns 0, or -1 if the model does not fit the kernel's limits. */
int oluc_batch(const oluc_model *m, const double *x, int64_t n, double *out)
{
    oluc_vb z[OLUC_MAXF], acc[OLUC_NHEAD];
    double acc5[OLUC_NHEAD], o[OLUC_NOUT];
    int bad[OLUC_BLOCK];
    const int nf = m->n_feat;
    int64_t s;
    int r, f, h, v;
    if (nf > OLUC_MAXF || nf < 1) return -1;
    for (s = 0; s < n; s += OLUC_BLOCK) {
        const int rows = (n - s) < OLUC_BLOCK ? (int)(n - s) : OLUC_BLOCK;
        for (r = 0; r < OLUC_BLOCK; ++r) {
            bad[r] = 0;
            for (f = 0; f < nf; ++f) {
                double x_rf = r < rows ? x[(s + r) * nf + f] : m->mean[f];
                if (!isfinite(x_rf)) { bad[r] = 1; x_rf = m->mean[f]; }
                z[f].v[r / OLUC_VW][r % OLUC_VW] = (float)((x_rf - m->mean[f]) / m->std[f]);
            }
        }
        for (h = 0; h < OLUC_NHEAD; ++h)
            for (v = 0; v < OLUC_NV; ++v) acc[h].v[v] = (oluc_vf){0.0f};
        oluc_nets_block(m, z, acc);
        for (r = 0; r < rows; ++r) {
            for (h = 0; h < OLUC_NHEAD; ++h) acc5[h] = m->head_offset[h] + (double)acc[h].v[r / OLUC_VW][r % OLUC_VW];
            oluc_finish(m, acc5, x[(s + r) * nf + m->range_col], o);
            for (h = 0; h < OLUC_NOUT; ++h) out[h * n + s + r] = bad[r] ? NAN : o[h];
        }
    }
    return 0;
}

/* One measurement from the radio's values (pm_db = rss - fppl): the seven values of models.cascade.Corrected
   (p_los, the combined range and sigma under ``mixture`` 0/1, then LoS and NLoS range and sigma). */
void oluc_one(const oluc_model *m, double range_m, double rss_dbm, double fppl_dbm, int mixture, double *out7)
{
    float z[OLUC_MAXF];
    double acc[OLUC_NHEAD], o[OLUC_NOUT];
    const double raw[4] = {range_m, rss_dbm, fppl_dbm, rss_dbm - fppl_dbm};
    int f, h, bad = 0;
    for (f = 0; f < m->n_feat; ++f) {
        double v = raw[m->feat_code[f]];
        if (!isfinite(v)) { bad = 1; v = m->mean[f]; }
        z[f] = (float)((v - m->mean[f]) / m->std[f]);
    }
    for (h = 0; h < OLUC_NHEAD; ++h) acc[h] = m->head_offset[h];
    oluc_nets_one(m, z, acc);
    oluc_finish(m, acc, range_m, o);
    out7[0] = o[0];
    out7[1] = mixture ? o[7] : o[5];
    out7[2] = mixture ? o[8] : o[6];
    for (h = 0; h < 4; ++h) out7[3 + h] = o[1 + h];
    if (bad)
        for (h = 0; h < 7; ++h) out7[h] = NAN;
}

/* The kernel's limits: widest layer, most features; returns the weight padding it needs (OLUC_PAD). */
int oluc_limits(int32_t *max_width, int32_t *max_features)
{
    *max_width = OLUC_MAXW;
    *max_features = OLUC_MAXF;
    return OLUC_PAD;
}
