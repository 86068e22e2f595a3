/* Compiled inner loop of the geometric refinement (spherecal.fit.geometric).
 *
 * The same computation as the module's numpy functions, reading by reading: the distances (4), their
 * Jacobian (5), the robust weights and losses (3), the isotropy and gain priors (7, 8) and the
 * Levenberg-Marquardt iteration of _lm, with the equation numbers of geometric.py's docstring. The
 * numpy path stays the reference (and the fallback where this module was not built); the tests run
 * both on the same problems and compare them (tests/fit/test_kernels.py).
 *
 * Readings are columns: X is a C-contiguous (d, n) float64 buffer, d = 2 or 3. Parameters theta =
 * (b_1..b_d, m_1..m_k) in the order of geometric.basis(): the diagonal, then the off-diagonal pairs
 * (j, k), j < k, row by row; "sphere" has one m. The GIL is released while the readings are
 * processed; lm keeps the readings' surface quantities between steps in two stores of 96 bytes per
 * reading (PyMem_RawMalloc, up to 65 536 readings, freed before it returns), nothing else is allocated.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define MAXD 3
#define MAXP 9
#define HUBER_C 1.345
#define TUKEY_C 4.685

enum model { SPHERE = 0, AXIS = 1, FULL = 2 };

/* the per-reading functions are inlined into loops specialised for each (d, model), so that their
 * loops over d unroll and their branches on the model fold away */
#if defined(__GNUC__)
#define HOT static inline __attribute__((always_inline))
#else
#define HOT static inline
#endif
/* the loops over readings are compiled twice on x86-64 Linux with GCC, for AVX2 (four values per
 * instruction) and for the baseline (two), and the loader picks the one the processor runs; no fused
 * multiply-add either way (setup.py compiles with -ffp-contract=off), so both give the same values */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

/* numpy.maximum / numpy.minimum: a NaN propagates (C's fmax and fmin drop it) */
static inline double npmax(double a, double b) { return a < b ? b : a; }
static inline double npmin(double a, double b) { return a > b ? b : a; }
enum loss { LINEAR = 0, HUBER = 1, TUKEY = 2 };

typedef struct {
    int d, model, k, p;
    int pj[3], pk[3]; /* off-diagonal pairs of the full model */
    int npairs;
    double tau;        /* isotropy prior width; <= 0 or not finite: off */
    double log_gain0;  /* gain prior: ln(F/s); not finite: off */
    double gain_sigma; /* gain prior width; 0: off */
} layout;

static int make_layout(layout *L, int d, int model) {
    if (d < 2 || d > MAXD || model < SPHERE || model > FULL) return 0;
    L->d = d;
    L->model = model;
    L->npairs = 0;
    for (int j = 0; j < d; j++)
        for (int k = j + 1; k < d; k++) {
            L->pj[L->npairs] = j;
            L->pk[L->npairs] = k;
            L->npairs++;
        }
    L->k = model == SPHERE ? 1 : model == AXIS ? d : d + L->npairs;
    L->p = d + L->k;
    L->tau = 0.0;
    L->log_gain0 = NAN;
    L->gain_sigma = 0.0;
    return 1;
}

/* M of the model's parameters m (geometric.matrix_of) */
HOT void matrix_dm(int d, int model, const double *m, double M[MAXD][MAXD]) {
    for (int j = 0; j < d; j++)
        for (int k = 0; k < d; k++) M[j][k] = 0.0;
    if (model == SPHERE) {
        for (int j = 0; j < d; j++) M[j][j] = m[0];
        return;
    }
    for (int j = 0; j < d; j++) M[j][j] = m[j];
    if (model == FULL) {
        int q = d;
        for (int j = 0; j < d; j++)
            for (int k = j + 1; k < d; k++, q++) M[j][k] = M[k][j] = m[q];
    }
}

static void matrix_of(const layout *L, const double *m, double M[MAXD][MAXD]) { matrix_dm(L->d, L->model, m, M); }

HOT double rho(double t, int loss) {
    double a = fabs(t);
    if (loss == LINEAR) return 0.5 * t * t;
    if (loss == HUBER) return a <= HUBER_C ? 0.5 * t * t : HUBER_C * a - 0.5 * HUBER_C * HUBER_C;
    double s = npmin(a * (1.0 / TUKEY_C), 1.0), v = 1.0 - s * s;
    return (TUKEY_C * TUKEY_C / 6.0) * (1.0 - v * v * v);
}

HOT double weight(double t, int loss) {
    double a = fabs(t);
    if (loss == LINEAR) return 1.0;
    if (loss == HUBER) return a <= HUBER_C ? 1.0 : HUBER_C / npmax(a, 1e-300);
    double s = a * (1.0 / TUKEY_C), v = 1.0 - s * s;
    return s < 1.0 ? v * v : 0.0;
}

/* determinant and inverse of M (d = 2, 3) */
static double det_inv(int d, double M[MAXD][MAXD], double Mi[MAXD][MAXD]) {
    if (d == 2) {
        double det = M[0][0] * M[1][1] - M[0][1] * M[1][0];
        Mi[0][0] = M[1][1] / det;
        Mi[1][1] = M[0][0] / det;
        Mi[0][1] = -M[0][1] / det;
        Mi[1][0] = -M[1][0] / det;
        return det;
    }
    double c00 = M[1][1] * M[2][2] - M[1][2] * M[2][1];
    double c01 = M[1][2] * M[2][0] - M[1][0] * M[2][2];
    double c02 = M[1][0] * M[2][1] - M[1][1] * M[2][0];
    double det = M[0][0] * c00 + M[0][1] * c01 + M[0][2] * c02;
    Mi[0][0] = c00 / det;
    Mi[1][0] = c01 / det;
    Mi[2][0] = c02 / det;
    Mi[0][1] = (M[0][2] * M[2][1] - M[0][1] * M[2][2]) / det;
    Mi[1][1] = (M[0][0] * M[2][2] - M[0][2] * M[2][0]) / det;
    Mi[2][1] = (M[0][1] * M[2][0] - M[0][0] * M[2][1]) / det;
    Mi[0][2] = (M[0][1] * M[1][2] - M[0][2] * M[1][1]) / det;
    Mi[1][2] = (M[0][2] * M[1][0] - M[0][0] * M[1][2]) / det;
    Mi[2][2] = (M[0][0] * M[1][1] - M[0][1] * M[1][0]) / det;
    return det;
}

static int iso_on(const layout *L) { return L->model != SPHERE && L->tau > 0 && isfinite(L->tau); }
static int gain_on(const layout *L) { return L->gain_sigma != 0.0 && !isnan(L->log_gain0); }

/* The prior rows (7, 8) and, when Jq is not NULL, their Jacobian (rows x p, row-major); returns
 * the number of rows (geometric.prior_residuals). */
static int prior_rows(const layout *L, const double *theta, double *q, double *Jq) {
    int d = L->d, p = L->p, rows = 0;
    double M[MAXD][MAXD];
    matrix_of(L, theta + d, M);
    if (iso_on(L)) {
        double mbar = 0.0;
        for (int j = 0; j < d; j++) mbar += M[j][j];
        mbar /= d;
        for (int j = 0; j < d; j++)
            for (int k = j; k < d; k++) {
                if (L->model == AXIS && j != k) continue;
                double w = j == k ? 1.0 : sqrt(2.0), delta = j == k ? 1.0 : 0.0;
                q[rows] = w * (M[j][k] / mbar - delta) / L->tau;
                if (Jq) {
                    double *row = Jq + rows * p;
                    for (int a = 0; a < d; a++) row[a] = 0.0;
                    for (int a = 0; a < L->k; a++) {
                        /* E_a[j, k] and tr(E_a)/d */
                        double Ejk, dmbar;
                        if (a < d) {
                            Ejk = (j == a && k == a) ? 1.0 : 0.0;
                            dmbar = 1.0 / d;
                        } else {
                            int pa = L->pj[a - d], pb = L->pk[a - d];
                            Ejk = ((j == pa && k == pb) || (j == pb && k == pa)) ? 1.0 : 0.0;
                            dmbar = 0.0;
                        }
                        row[d + a] = (w * (Ejk / mbar - M[j][k] * dmbar / (mbar * mbar))) / L->tau;
                    }
                }
                rows++;
            }
    }
    if (gain_on(L)) {
        double Mi[MAXD][MAXD];
        double det = det_inv(d, M, Mi);
        if (det > 0) {
            q[rows] = (L->log_gain0 + log(det) / d) / L->gain_sigma;
            if (Jq) {
                double *row = Jq + rows * p;
                for (int a = 0; a < d; a++) row[a] = 0.0;
                for (int a = 0; a < L->k; a++) {
                    double tr;
                    if (L->model == SPHERE) {
                        tr = 0.0;
                        for (int j = 0; j < d; j++) tr += Mi[j][j];
                    } else if (a < d) {
                        tr = Mi[a][a];
                    } else {
                        int pa = L->pj[a - d], pb = L->pk[a - d];
                        tr = Mi[pb][pa] + Mi[pa][pb];
                    }
                    row[d + a] = tr / d / L->gain_sigma;
                }
            }
            rows++;
        }
    }
    return rows;
}

static double prior_value(const layout *L, const double *theta) {
    double q[MAXP + 1];
    int rows = prior_rows(L, theta, q, NULL);
    double v = 0.0;
    for (int i = 0; i < rows; i++) v += q[i] * q[i];
    return 0.5 * v;
}

/* Readings are processed in blocks of BLOCK, each quantity of eqs. (4) and (5) as an array over the
 * block: every loop below is straight-line code over i, which the compiler turns into vector
 * instructions (numpy's speed on each operation without its passes over memory). */
enum { BLOCK = 64 };
#define STORE_MAX 65536 /* readings whose surface quantities lm keeps between steps (2 x 96 bytes each) */

typedef struct {
    double e[MAXD][BLOCK], u[MAXD][BLOCK], Mu[MAXD][BLOCK];
    double in[BLOCK], ig[BLOCK], r[BLOCK]; /* 1/n, 1/g (products by reciprocals instead of divisions) */
} block;

/* out[j][i] = sum_k M[j][k] a[k][i] over a block: each j one loop over i (d is a constant where this
 * is inlined, so the sum over k is unrolled) */
HOT void block_matvec(int d, double M[MAXD][MAXD], double a[MAXD][BLOCK], int m, double out[MAXD][BLOCK]) {
    for (int j = 0; j < d; j++) {
        double m0 = M[j][0], m1 = M[j][1], m2 = d == 3 ? M[j][2] : 0.0;
        if (d == 3)
            for (int i = 0; i < m; i++) out[j][i] = m0 * a[0][i] + m1 * a[1][i] + m2 * a[2][i];
        else
            for (int i = 0; i < m; i++) out[j][i] = m0 * a[0][i] + m1 * a[1][i];
    }
}

/* sum_j a[j][i] b[j][i] */
HOT void block_inner(int d, double a[MAXD][BLOCK], double b[MAXD][BLOCK], int m, double *out) {
    if (d == 3)
        for (int i = 0; i < m; i++) out[i] = a[0][i] * b[0][i] + a[1][i] * b[1][i] + a[2][i] * b[2][i];
    else
        for (int i = 0; i < m; i++) out[i] = a[0][i] * b[0][i] + a[1][i] * b[1][i];
}

/* the model's a^T E_p b over a block (bilinear above): out[q][i] */
HOT void block_bilinear(int d, int model, double a[MAXD][BLOCK], double b[MAXD][BLOCK], int m,
                        double out[MAXP][BLOCK]) {
    if (model == SPHERE) {
        block_inner(d, a, b, m, out[0]);
        return;
    }
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) out[j][i] = a[j][i] * b[j][i];
    if (model == FULL) {
        int q = d;
        for (int j = 0; j < d; j++)
            for (int k = j + 1; k < d; k++, q++)
                for (int i = 0; i < m; i++) out[q][i] = a[j][i] * b[k][i] + a[k][i] * b[j][i];
    }
}

/* eq. (4) for readings i0 .. i0 + m - 1 */
HOT void block_surface(int d, const double *b, double M[MAXD][MAXD], const double *X, Py_ssize_t n, Py_ssize_t i0,
                       int m, block *B) {
    double y[MAXD][BLOCK], t[BLOCK];
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) B->e[j][i] = X[j * n + i0 + i] - b[j];
    block_matvec(d, M, B->e, m, y);
    block_inner(d, y, y, m, t);
    for (int i = 0; i < m; i++) {
        t[i] = npmax(sqrt(t[i]), 1e-12); /* n */
        B->in[i] = 1.0 / t[i];
    }
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) B->u[j][i] = y[j][i] * B->in[i];
    block_matvec(d, M, B->u, m, B->Mu);
    block_inner(d, B->Mu, B->Mu, m, B->ig);
    for (int i = 0; i < m; i++) {
        B->ig[i] = 1.0 / npmax(sqrt(B->ig[i]), 1e-12);
        B->r[i] = (t[i] - 1.0) * B->ig[i];
    }
}

/* the Jacobian (5) of the block's readings: J[a][i] */
HOT void block_jacobian(int d, int model, double M[MAXD][MAXD], block *B, int m, double J[MAXP][BLOCK]) {
    int k = model == SPHERE ? 1 : model == AXIS ? d : d + d * (d - 1) / 2;
    double V[MAXD][BLOCK], W[MAXD][BLOCK], T[MAXD][BLOCK], rg[BLOCK], wu[BLOCK], dg[MAXP][BLOCK], dg2[MAXP][BLOCK];
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) V[j][i] = B->Mu[j][i] * B->ig[i];
    for (int i = 0; i < m; i++) rg[i] = B->r[i] * B->ig[i];
    block_matvec(d, M, V, m, W);
    block_inner(d, W, B->u, m, wu);
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) T[j][i] = W[j][i] - wu[i] * B->u[j][i];
    block_matvec(d, M, T, m, W); /* W = M T */
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) J[j][i] = (-B->Mu[j][i]) * B->ig[i] + rg[i] * (W[j][i] * B->in[i]);
    for (int j = 0; j < d; j++)
        for (int i = 0; i < m; i++) T[j][i] *= B->in[i];
    block_bilinear(d, model, B->u, B->e, m, J + d);
    block_bilinear(d, model, V, B->u, m, dg);
    block_bilinear(d, model, T, B->e, m, dg2);
    for (int q = 0; q < k; q++)
        for (int i = 0; i < m; i++) J[d + q][i] = J[d + q][i] * B->ig[i] - (dg[q][i] + dg2[q][i]) * rg[i];
}

/* sum_i a_i b_i over a block, in four interleaved partial sums (which the compiler turns into
 * vector instructions; a single running sum cannot be reordered without -ffast-math) */
HOT double dot(const double *a, const double *b, int m) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int i = 0;
    for (; i + 4 <= m; i += 4) {
        s0 += a[i] * b[i];
        s1 += a[i + 1] * b[i + 1];
        s2 += a[i + 2] * b[i + 2];
        s3 += a[i + 3] * b[i + 3];
    }
    for (; i < m; i++) s0 += a[i] * b[i];
    return (s0 + s1) + (s2 + s3);
}

HOT double sum(const double *a, int m) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int i = 0;
    for (; i + 4 <= m; i += 4) {
        s0 += a[i];
        s1 += a[i + 1];
        s2 += a[i + 2];
        s3 += a[i + 3];
    }
    for (; i < m; i++) s0 += a[i];
    return (s0 + s1) + (s2 + s3);
}

/* rho (or, with weights, rho'(t)/t) of t = r_i / sigma over a block, one loop per loss */
HOT void block_loss(int loss, int want_weights, const double *r, double isig, int m, double *out) {
    if (want_weights) {
        if (loss == LINEAR)
            for (int i = 0; i < m; i++) out[i] = 1.0;
        else if (loss == HUBER)
            for (int i = 0; i < m; i++) out[i] = weight(r[i] * isig, HUBER);
        else
            for (int i = 0; i < m; i++) out[i] = weight(r[i] * isig, TUKEY);
    } else {
        if (loss == LINEAR)
            for (int i = 0; i < m; i++) out[i] = rho(r[i] * isig, LINEAR);
        else if (loss == HUBER)
            for (int i = 0; i < m; i++) out[i] = rho(r[i] * isig, HUBER);
        else
            for (int i = 0; i < m; i++) out[i] = rho(r[i] * isig, TUKEY);
    }
}

/* the data part of the objective of eq. (3), for one (d, model) */
HOT double data_objective(int d, int model, const double *theta, const double *X, Py_ssize_t n, int loss,
                          double sigma, block *store) {
    double M[MAXD][MAXD], rh[BLOCK], data = 0.0, isig = 1.0 / sigma;
    block local;
    matrix_dm(d, model, theta + d, M);
    for (Py_ssize_t i0 = 0; i0 < n; i0 += BLOCK) {
        int m = n - i0 < BLOCK ? (int)(n - i0) : BLOCK;
        block *B = store ? store + i0 / BLOCK : &local;
        block_surface(d, theta, M, X, n, i0, m, B);
        block_loss(loss, 0, B->r, isig, m, rh);
        data += sum(rh, m);
    }
    return data;
}

/* the data part of A = J^T W J / sigma^2 and g = J^T W r / sigma^2 of eq. (3) (before the division
 * by sigma^2), upper triangle of A */
HOT void data_normal(int d, int model, const double *theta, const double *X, Py_ssize_t n, int loss, double sigma,
                     block *store, double A[MAXP][MAXP], double *g) {
    int p = d + (model == SPHERE ? 1 : model == AXIS ? d : d + d * (d - 1) / 2);
    double M[MAXD][MAXD], J[MAXP][BLOCK], JW[MAXP][BLOCK], w[BLOCK], isig = 1.0 / sigma;
    block local;
    matrix_dm(d, model, theta + d, M);
    for (Py_ssize_t i0 = 0; i0 < n; i0 += BLOCK) {
        int m = n - i0 < BLOCK ? (int)(n - i0) : BLOCK;
        block *B = store ? store + i0 / BLOCK : &local;
        if (!store) block_surface(d, theta, M, X, n, i0, m, B);
        block_jacobian(d, model, M, B, m, J);
        block_loss(loss, 1, B->r, isig, m, w);
        for (int a = 0; a < p; a++)
            for (int i = 0; i < m; i++) JW[a][i] = J[a][i] * w[i];
        for (int a = 0; a < p; a++) {
            g[a] += dot(JW[a], B->r, m);
            for (int c = a; c < p; c++) A[a][c] += dot(JW[a], J[c], m);
        }
    }
}

HOT void distances_dm(int d, int model, const double *theta, const double *X, Py_ssize_t n, double *r) {
    double M[MAXD][MAXD];
    block B;
    matrix_dm(d, model, theta + d, M);
    for (Py_ssize_t i0 = 0; i0 < n; i0 += BLOCK) {
        int m = n - i0 < BLOCK ? (int)(n - i0) : BLOCK;
        block_surface(d, theta, M, X, n, i0, m, &B);
        memcpy(r + i0, B.r, sizeof(double) * m);
    }
}

#define DISPATCH(L, call)                                            \
    ((L)->d == 3 ? ((L)->model == FULL ? call(3, FULL)               \
                    : (L)->model == AXIS ? call(3, AXIS) : call(3, SPHERE)) \
                 : ((L)->model == FULL ? call(2, FULL)               \
                    : (L)->model == AXIS ? call(2, AXIS) : call(2, SPHERE)))

/* the distances (4) and their Jacobian (5) of every reading: r (n), J (p, n) row-major */
HOT void jacobian_dm(int d, int model, const double *theta, const double *X, Py_ssize_t n, double *r, double *Jout) {
    int p = d + (model == SPHERE ? 1 : model == AXIS ? d : d + d * (d - 1) / 2);
    double M[MAXD][MAXD], J[MAXP][BLOCK];
    block B;
    matrix_dm(d, model, theta + d, M);
    for (Py_ssize_t i0 = 0; i0 < n; i0 += BLOCK) {
        int m = n - i0 < BLOCK ? (int)(n - i0) : BLOCK;
        block_surface(d, theta, M, X, n, i0, m, &B);
        block_jacobian(d, model, M, &B, m, J);
        memcpy(r + i0, B.r, sizeof(double) * m);
        for (int a = 0; a < p; a++) memcpy(Jout + a * n + i0, J[a], sizeof(double) * m);
    }
}

static CLONES double data_objective_any(const layout *L, const double *theta, const double *X, Py_ssize_t n, int loss,
                                       double sigma, block *store) {
#define OBJ(d, model) data_objective(d, model, theta, X, n, loss, sigma, store)
    return DISPATCH(L, OBJ);
#undef OBJ
}

static CLONES void data_normal_any(const layout *L, const double *theta, const double *X, Py_ssize_t n, int loss,
                                   double sigma, block *store, double A[MAXP][MAXP], double *g) {
#define NORMAL(d, model) (data_normal(d, model, theta, X, n, loss, sigma, store, A, g), 0)
    (void)DISPATCH(L, NORMAL);
#undef NORMAL
}

static CLONES void distances_any(const layout *L, const double *theta, const double *X, Py_ssize_t n, double *r) {
#define DIST(d, model) (distances_dm(d, model, theta, X, n, r), 0)
    (void)DISPATCH(L, DIST);
#undef DIST
}

static CLONES void jacobian_any(const layout *L, const double *theta, const double *X, Py_ssize_t n, double *r,
                                double *J) {
#define JAC(d, model) (jacobian_dm(d, model, theta, X, n, r, J), 0)
    (void)DISPATCH(L, JAC);
#undef JAC
}

/* objective of eq. (3); with ``store`` (ceil(n / BLOCK) blocks, or NULL) the readings' surface
 * quantities are kept there for normal_equations at the same theta */
static double objective(const layout *L, const double *theta, const double *X, Py_ssize_t n, int loss, double sigma,
                        block *store) {
    return data_objective_any(L, theta, X, n, loss, sigma, store) + prior_value(L, theta);
}

/* A = J^T W J / sigma^2 + Jq^T Jq and g = J^T W r / sigma^2 + Jq^T q, eq. (3) */
static void normal_equations(const layout *L, const double *theta, const double *X, Py_ssize_t n, int loss,
                             double sigma, block *store, double A[MAXP][MAXP], double *g) {
    int p = L->p;
    for (int a = 0; a < p; a++) {
        g[a] = 0.0;
        for (int b = 0; b < p; b++) A[a][b] = 0.0;
    }
    data_normal_any(L, theta, X, n, loss, sigma, store, A, g);
    double s2 = sigma * sigma, q[MAXP + 1], Jq[(MAXP + 1) * MAXP];
    int rows = prior_rows(L, theta, q, Jq);
    for (int a = 0; a < p; a++) {
        g[a] /= s2;
        for (int b = a; b < p; b++) A[a][b] /= s2;
        for (int i = 0; i < rows; i++) {
            g[a] += Jq[i * p + a] * q[i];
            for (int b = a; b < p; b++) A[a][b] += Jq[i * p + a] * Jq[i * p + b];
        }
        for (int b = 0; b < a; b++) A[a][b] = A[b][a];
    }
}

/* H x = rhs by Gaussian elimination with partial pivoting; 0 when a pivot is exactly zero (where
 * LAPACK's gesv, and so numpy.linalg.solve, reports a singular matrix) */
static int solve(int p, double H[MAXP][MAXP], double *rhs, double *x) {
    for (int c = 0; c < p; c++) {
        int piv = c;
        for (int r = c + 1; r < p; r++)
            if (fabs(H[r][c]) > fabs(H[piv][c])) piv = r;
        if (H[piv][c] == 0.0) return 0;
        if (piv != c) {
            for (int k = 0; k < p; k++) {
                double t = H[c][k];
                H[c][k] = H[piv][k];
                H[piv][k] = t;
            }
            double t = rhs[c];
            rhs[c] = rhs[piv];
            rhs[piv] = t;
        }
        for (int r = c + 1; r < p; r++) {
            double f = H[r][c] / H[c][c];
            if (f == 0.0) continue;
            for (int k = c; k < p; k++) H[r][k] -= f * H[c][k];
            rhs[r] -= f * rhs[c];
        }
    }
    for (int c = p - 1; c >= 0; c--) {
        double s = rhs[c];
        for (int k = c + 1; k < p; k++) s -= H[c][k] * x[k];
        x[c] = s / H[c][c];
    }
    return 1;
}

static double vnorm(int p, const double *a) {
    double s = 0.0;
    for (int j = 0; j < p; j++) s += a[j] * a[j];
    return sqrt(s);
}

/* geometric._lm: IRLS Levenberg-Marquardt at fixed sigma; theta updated in place */
static void lm(const layout *L, double *theta, const double *X, Py_ssize_t n, int loss, double sigma, int max_iter,
               double tol, double ftol, double *f_out, int *it_out, int *conv_out) {
    int p = L->p, it = 0, converged = 0;
    /* the surface quantities at theta, kept from the objective for the next normal equations (an
     * accepted step's objective computed them): two stores, swapped on acceptance; none when the
     * readings are too many to keep (each block recomputes them then) */
    block *cur = NULL, *nxt = NULL;
    Py_ssize_t nblocks = (n + BLOCK - 1) / BLOCK;
    if (n <= STORE_MAX && nblocks > 0) {
        cur = PyMem_RawMalloc(sizeof(block) * nblocks);
        nxt = PyMem_RawMalloc(sizeof(block) * nblocks);
        if (!cur || !nxt) {
            PyMem_RawFree(cur);
            PyMem_RawFree(nxt);
            cur = nxt = NULL;
        }
    }
    double lam = 1e-3, f = objective(L, theta, X, n, loss, sigma, cur);
    double A[MAXP][MAXP], H[MAXP][MAXP], g[MAXP], rhs[MAXP], step[MAXP], cand[MAXP], damp[MAXP];
    for (it = 1; it <= max_iter; it++) {
        normal_equations(L, theta, X, n, loss, sigma, cur, A, g);
        for (int a = 0; a < p; a++) damp[a] = npmax(A[a][a], 1e-12);
        int improved = 0;
        double f_new = 0.0;
        for (int tries = 0; tries < 30; tries++) {
            memcpy(H, A, sizeof H);
            for (int a = 0; a < p; a++) {
                H[a][a] += lam * damp[a];
                rhs[a] = g[a];
            }
            if (!solve(p, H, rhs, step)) {
                lam *= 10;
                continue;
            }
            for (int a = 0; a < p; a++) {
                step[a] = -step[a];
                cand[a] = theta[a] + step[a];
            }
            f_new = objective(L, cand, X, n, loss, sigma, nxt);
            if (isfinite(f_new) && f_new <= f) {
                improved = 1;
                break;
            }
            lam *= 10;
        }
        if (!improved) {
            converged = 1; /* no step lowers the objective: a minimum to working precision */
            break;
        }
        int small = vnorm(p, step) <= tol * (1.0 + vnorm(p, theta));
        double f_old = f;
        memcpy(theta, cand, sizeof(double) * p);
        f = f_new;
        block *t = cur;
        cur = nxt;
        nxt = t;
        lam = npmax(lam / 10, 1e-12);
        if (small || (f_old - f) <= ftol * npmax(f_old, 1e-300)) {
            converged = 1;
            break;
        }
    }
    PyMem_RawFree(cur);
    PyMem_RawFree(nxt);
    if (it > max_iter) it = max_iter;
    *f_out = f;
    *it_out = it;
    *conv_out = converged;
}

/* ---- Python interface ----
 * Every array is taken through the buffer protocol and checked before any reading is touched:
 * C-contiguous, aligned float64 of the expected shape (X (d, n), theta (p,), r (n,), J (p, n)). */

/* the arrays of one call: released together */
typedef struct {
    Py_buffer view[4];
    int held;
} arrays;

static void release(arrays *A) {
    for (int i = 0; i < A->held; i++) PyBuffer_Release(&A->view[i]);
    A->held = 0;
}

/* take obj as a float64 array of ndim dimensions and shape (s0, s1) (-1: any); NULL with an error if not */
static const Py_buffer *take(arrays *A, PyObject *obj, const char *name, int writable, int ndim, Py_ssize_t s0,
                             Py_ssize_t s1) {
    Py_buffer *v = &A->view[A->held];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s must be a %sC-contiguous float64 array", name, writable ? "writable " : "");
        return NULL;
    }
    A->held++;
    const char *f = v->format ? v->format : "B";
    if (*f == '@' || *f == '=') f++;
    int ok = v->itemsize == (Py_ssize_t)sizeof(double) && strcmp(f, "d") == 0 && v->ndim == ndim &&
             (s0 < 0 || v->shape[0] == s0) && (ndim < 2 || s1 < 0 || v->shape[1] == s1) &&
             ((size_t)v->buf % sizeof(double)) == 0;
    if (!ok) {
        if (ndim == 1)
            PyErr_Format(PyExc_ValueError, "%s must be an aligned float64 array of shape (%zd,)", name, s0);
        else if (s1 < 0)
            PyErr_Format(PyExc_ValueError, "%s must be an aligned float64 array of shape (%zd, n)", name, s0);
        else
            PyErr_Format(PyExc_ValueError, "%s must be an aligned float64 array of shape (%zd, %zd)", name, s0, s1);
        return NULL;
    }
    return v;
}

/* the layout and the readings X (d, n), then theta (p,), writable for lm */
static int take_problem(arrays *A, PyObject *theta, PyObject *X, int d, int model, int writable_theta, layout *L,
                        const double **x, double **th, Py_ssize_t *n) {
    if (!make_layout(L, d, model)) {
        PyErr_Format(PyExc_ValueError, "d must be 2 or 3 and model 0, 1 or 2 (got d=%d, model=%d)", d, model);
        return 0;
    }
    const Py_buffer *vx = take(A, X, "X", 0, 2, d, -1);
    if (!vx) return 0;
    const Py_buffer *vt = take(A, theta, "theta", writable_theta, 1, L->p, -1);
    if (!vt) return 0;
    *x = (const double *)vx->buf;
    *th = (double *)vt->buf;
    *n = vx->shape[1];
    return 1;
}

/* take_problem, then the loss and the priors of an objective (lm, objective) */
static int take_fit_problem(arrays *A, PyObject *theta, PyObject *X, int d, int model, int writable_theta, int loss,
                            double tau, double log_gain0, double gain_sigma, layout *L, const double **x, double **th,
                            Py_ssize_t *n) {
    if (!take_problem(A, theta, X, d, model, writable_theta, L, x, th, n)) return 0;
    if (loss < LINEAR || loss > TUKEY) {
        PyErr_Format(PyExc_ValueError, "loss must be 0, 1 or 2 (got %d)", loss);
        return 0;
    }
    L->tau = tau;
    L->log_gain0 = log_gain0;
    L->gain_sigma = gain_sigma;
    return 1;
}

static PyObject *py_lm(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *otheta, *oX, *out = NULL;
    int d, model, loss, max_iter;
    double sigma, tau, log_gain0, gain_sigma, tol, ftol;
    if (!PyArg_ParseTuple(args, "OOiiiddddidd", &otheta, &oX, &d, &model, &loss, &sigma, &tau, &log_gain0,
                          &gain_sigma, &max_iter, &tol, &ftol))
        return NULL;
    arrays A = {.held = 0};
    layout L;
    const double *x;
    double *th;
    Py_ssize_t n;
    if (take_fit_problem(&A, otheta, oX, d, model, 1, loss, tau, log_gain0, gain_sigma, &L, &x, &th, &n)) {
        double f = 0.0;
        int it = 0, conv = 0;
        if (max_iter < 0) max_iter = 0; /* as numpy's loop: no iteration */
        Py_BEGIN_ALLOW_THREADS
        lm(&L, th, x, n, loss, sigma, max_iter, tol, ftol, &f, &it, &conv);
        Py_END_ALLOW_THREADS
        out = Py_BuildValue("(diO)", f, it, conv ? Py_True : Py_False);
    }
    release(&A);
    return out;
}

static PyObject *py_distances(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *otheta, *oX, *oout;
    int d, model, ok = 0;
    if (!PyArg_ParseTuple(args, "OOiiO", &otheta, &oX, &d, &model, &oout)) return NULL;
    arrays A = {.held = 0};
    layout L;
    const double *x;
    double *th;
    Py_ssize_t n;
    const Py_buffer *vr;
    if (take_problem(&A, otheta, oX, d, model, 0, &L, &x, &th, &n) && (vr = take(&A, oout, "out", 1, 1, n, -1))) {
        double *r = (double *)vr->buf;
        Py_BEGIN_ALLOW_THREADS
        distances_any(&L, th, x, n, r);
        Py_END_ALLOW_THREADS
        ok = 1;
    }
    release(&A);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_jacobian(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *otheta, *oX, *o_r, *oJ;
    int d, model, ok = 0;
    if (!PyArg_ParseTuple(args, "OOiiOO", &otheta, &oX, &d, &model, &o_r, &oJ)) return NULL;
    arrays A = {.held = 0};
    layout L;
    const double *x;
    double *th;
    Py_ssize_t n;
    const Py_buffer *vr, *vJ;
    if (take_problem(&A, otheta, oX, d, model, 0, &L, &x, &th, &n) && (vr = take(&A, o_r, "r", 1, 1, n, -1)) &&
        (vJ = take(&A, oJ, "J", 1, 2, L.p, n))) {
        double *rr = (double *)vr->buf, *JJ = (double *)vJ->buf;
        Py_BEGIN_ALLOW_THREADS
        jacobian_any(&L, th, x, n, rr, JJ);
        Py_END_ALLOW_THREADS
        ok = 1;
    }
    release(&A);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_objective(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *otheta, *oX, *out = NULL;
    int d, model, loss;
    double sigma, tau, log_gain0, gain_sigma;
    if (!PyArg_ParseTuple(args, "OOiiidddd", &otheta, &oX, &d, &model, &loss, &sigma, &tau, &log_gain0, &gain_sigma))
        return NULL;
    arrays A = {.held = 0};
    layout L;
    const double *x;
    double *th;
    Py_ssize_t n;
    if (take_fit_problem(&A, otheta, oX, d, model, 0, loss, tau, log_gain0, gain_sigma, &L, &x, &th, &n)) {
        double f;
        Py_BEGIN_ALLOW_THREADS
        f = objective(&L, th, x, n, loss, sigma, NULL);
        Py_END_ALLOW_THREADS
        out = PyFloat_FromDouble(f);
    }
    release(&A);
    return out;
}

static PyMethodDef methods[] = {
    {"objective", py_objective, METH_VARARGS,
     "objective(theta, X, d, model, loss, sigma, tau, log_gain0, gain_sigma) -> the objective of eq. (3) "
     "(priors as for lm)."},
    {"jacobian", py_jacobian, METH_VARARGS,
     "jacobian(theta, X, d, model, r, J): the distances (4) of columns X (d, n) into r (n float64) and their "
     "Jacobian (5) into J (p x n float64, C order)."},
    {"lm", py_lm, METH_VARARGS,
     "lm(theta, X, d, model, loss, sigma, tau, log_gain0, gain_sigma, max_iter, tol, ftol) -> (f, iterations, "
     "converged): geometric._lm on columns X (d, n); theta (float64, writable) is updated in place. tau <= 0 or "
     "nan: no isotropy prior; log_gain0 nan or gain_sigma 0: no gain prior."},
    {"distances", py_distances, METH_VARARGS,
     "distances(theta, X, d, model, out): the distances (4) of columns X (d, n) written to out (n float64)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernels",
                                    "Compiled inner loop of spherecal.fit.geometric (see _kernels.c).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
