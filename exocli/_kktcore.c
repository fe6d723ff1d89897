/*
 * exocli._kktcore: the active-set loop of the MPC's QP certificate (exocli/mpc.py) in C.
 *
 * The same algorithm as the numpy reference mpc._active_set_solve_py / mpc._kkt_solve_py
 * (their docstrings describe it; tests/test_mpc.py checks that both agree to ~1e-10):
 *
 *   for it in 0..rounds: solve the KKT system of the working set W,
 *       [P  A'] [x  ]   [-q   ]
 *       [A  0 ] [lam] = [hC[W]],   A = C[W],
 *   residuals r = C x - hC; stop when max r <= feas and min lam >= -tol (certified);
 *   give up on the first round when more than 2 rounds rows are violated or negative;
 *   give up when a row of W is the most violated one; else the row of the most negative
 *   multiplier leaves W or, if there is none, the most violated row enters it.
 *
 * The KKT solve keeps the reference's special cases: rows of G whose variables are all
 * fixed by box rows of W are solved without (multiplier 0, cache["m"], cache["supp"]); an
 * exactly singular KKT matrix is retried with -1e-10 on the multiplier block's diagonal;
 * the LU factors are kept in the cache dict (cache["key"], cache["lu"]) for the next call
 * with the same W when W has no row of cache["volatile"]. The C key is b"C" + W's bytes,
 * so it never equals a key of the numpy reference (W.tobytes()) and either may share a
 * cache; popping cache["key"] (a new Hessian) invalidates both.
 *
 * Why C: a KKT matrix is ~40x40 and the loop needs up to ~9 solves per tick; in numpy
 * each solve cost 60-110 us, mostly call overhead around a ~10 us LAPACK dgetrf (measured
 * on a damped-elbow session). The factorisation itself stays LAPACK's: scipy's dgetrf /
 * dgetrs, the reference's own routines, called through scipy.linalg.cython_lapack's
 * function pointers (no link-time dependency; see "dense LU" below for why not a
 * hand-written LU). The residuals are a plain loop.
 *
 * Plain C99, Python's buffer protocol only (no numpy headers): the caller passes the
 * output buffers (mpc._active_set_solve_c allocates them).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* W_out is written as Py_ssize_t, read by numpy as int64 */
typedef char kkt_ssize_is_int64[(sizeof(Py_ssize_t) == sizeof(int64_t)) ? 1 : -1];

/* ------------------------------------------------------------------ buffers */

/* A C-contiguous buffer of `ndim` dims, item kind 'd' (float64), 'i' (int64) or 'b'
 * (bool / uint8). dims[k] < 0: any size (returned in shape). 0 with an exception set. */
static int
get_buf(PyObject *obj, Py_buffer *v, char kind, int ndim, const Py_ssize_t *dims,
        int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous%s numpy array", name,
                     writable ? " writable" : "");
        return 0;
    }
    const char *f = v->format ? v->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    int ok;
    if (kind == 'd')
        ok = strcmp(f, "d") == 0 && v->itemsize == 8;
    else if (kind == 'i')
        ok = (strcmp(f, "l") == 0 || strcmp(f, "q") == 0 || strcmp(f, "n") == 0)
             && v->itemsize == 8;
    else
        ok = (strcmp(f, "?") == 0 || strcmp(f, "B") == 0 || strcmp(f, "b") == 0)
             && v->itemsize == 1;
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s must have dtype %s, got format '%s'", name,
                     kind == 'd' ? "float64" : kind == 'i' ? "int64 (intp)" : "bool",
                     v->format ? v->format : "B");
        PyBuffer_Release(v);
        return 0;
    }
    if (v->ndim != ndim) {
        PyErr_Format(PyExc_ValueError, "%s must be %d-dimensional, got %d dimensions", name,
                     ndim, v->ndim);
        PyBuffer_Release(v);
        return 0;
    }
    for (int k = 0; k < ndim; k++) {
        if (dims[k] >= 0 && v->shape[k] != dims[k]) {
            PyErr_Format(PyExc_ValueError, "%s has shape[%d] = %zd, expected %zd", name, k,
                         v->shape[k], dims[k]);
            PyBuffer_Release(v);
            return 0;
        }
    }
    return 1;
}

/* ------------------------------------------------------------------ the problem */

typedef struct {
    Py_ssize_t nv, mc;
    const double *P, *q, *C, *hC;
    PyObject *cache;            /* dict or NULL */
    /* read from the cache on first need (as the reference reads them) */
    int have_m, have_supp, have_vol;
    Py_ssize_t m;
    Py_buffer supp, vol;        /* (m, nv) and (mc,) bool */
    /* workspace */
    double *K;                  /* (nv + kmax)^2 */
    double *rhs;                /* nv + kmax */
    int *piv;                   /* nv + kmax (LAPACK's ipiv, 1-based) */
    Py_ssize_t *Wr;             /* kmax: W without its dependent rows */
    unsigned char *fixed;       /* nv */
    unsigned char *keep;        /* kmax */
    double *sol2;               /* nv + kmax */
} Prob;

static int
cache_m(Prob *p)
{
    if (p->have_m)
        return 1;
    PyObject *o = PyDict_GetItemString(p->cache, "m");  /* borrowed */
    if (o == NULL) {
        PyErr_SetString(PyExc_KeyError, "m");
        return 0;
    }
    Py_ssize_t m = PyNumber_AsSsize_t(o, PyExc_OverflowError);
    if (m == -1 && PyErr_Occurred())
        return 0;
    if (m < 0 || m > p->mc) {
        PyErr_Format(PyExc_ValueError, "cache['m'] = %zd outside [0, %zd]", m, p->mc);
        return 0;
    }
    p->m = m;
    p->have_m = 1;
    return 1;
}

static int
cache_supp(Prob *p)
{
    if (p->have_supp)
        return 1;
    PyObject *o = PyDict_GetItemString(p->cache, "supp");
    if (o == NULL) {
        PyErr_SetString(PyExc_KeyError, "supp");
        return 0;
    }
    Py_ssize_t dims[2] = {p->m, p->nv};
    if (!get_buf(o, &p->supp, 'b', 2, dims, 0, "cache['supp']"))
        return 0;
    p->have_supp = 1;
    return 1;
}

static int
cache_vol(Prob *p)
{
    if (p->have_vol)
        return 1;
    PyObject *o = PyDict_GetItemString(p->cache, "volatile");
    if (o == NULL) {
        PyErr_SetString(PyExc_KeyError, "volatile");
        return 0;
    }
    Py_ssize_t dims[1] = {p->mc};
    if (!get_buf(o, &p->vol, 'b', 1, dims, 0, "cache['volatile']"))
        return 0;
    p->have_vol = 1;
    return 1;
}

/* ------------------------------------------------------------------ dense LU */

/* LAPACK dgetrf / dgetrs of scipy (scipy.linalg.cython_lapack's capsules, read at import):
 * the very routines the numpy reference calls through scipy.linalg.lapack, so both get
 * the same factors and solutions to the last bit. That matters on working sets that are
 * dependent to rounding (KKT condition ~1e17, not caught by the support rule): their
 * multipliers are rounding noise of the factorisation, and the next row to change
 * follows it. A hand-written LU (tried first) agreed on well-posed systems but took
 * another path on 1 of 595 active-set calls of a damped-elbow session, where the
 * reference certified and it gave up. Fortran ints, column-major matrices. */
typedef void (*dgetrf_t)(int *m, int *n, double *a, int *lda, int *ipiv, int *info);
typedef void (*dgetrs_t)(char *trans, int *n, int *nrhs, double *a, int *lda, int *ipiv,
                         double *b, int *ldb, int *info);
static dgetrf_t lapack_dgetrf = NULL;
static dgetrs_t lapack_dgetrs = NULL;

/* In-place LU (LAPACK dgetrf) of the column-major n x n matrix A; info > 0: an exactly
 * zero pivot (singular). */
static int
lu_factor(double *A, Py_ssize_t n, int *piv)
{
    int nn = (int)n, info = 0;
    lapack_dgetrf(&nn, &nn, A, &nn, piv, &info);
    return info;
}

/* Solve with the factors of lu_factor (LAPACK dgetrs): b is overwritten. */
static int
lu_solve(double *LU, Py_ssize_t n, int *piv, double *b)
{
    int nn = (int)n, one = 1, info = 0;
    char trans = 'N';
    if (n == 0)
        return 0;
    lapack_dgetrs(&trans, &nn, &one, LU, &nn, piv, b, &nn, &info);
    return info;
}

static int
all_finite_sum(const double *v, Py_ssize_t n)
{
    /* the reference's math.isfinite(sol.sum()) (an overflowing sum also fails) */
    double s = 0.0;
    for (Py_ssize_t i = 0; i < n; i++)
        s += v[i];
    return isfinite(s);
}

/* The KKT matrix of W (k rows) into p->K, column-major (LAPACK's order); reg: -1e-10 on
 * the multiplier diagonal. */
static void
build_kkt(Prob *p, const Py_ssize_t *W, Py_ssize_t k, int reg)
{
    Py_ssize_t nv = p->nv, n = nv + k;
    double *K = p->K;
    memset(K, 0, (size_t)(n * n) * sizeof(double));
    for (Py_ssize_t i = 0; i < nv; i++)          /* K[i, j] = P[i, j] at K[j n + i] */
        for (Py_ssize_t j = 0; j < nv; j++)
            K[j * n + i] = p->P[i * nv + j];
    for (Py_ssize_t a = 0; a < k; a++) {
        const double *row = p->C + W[a] * nv;
        for (Py_ssize_t i = 0; i < nv; i++) {
            K[(nv + a) * n + i] = row[i];        /* K[i, nv + a] = A[a, i] */
            K[i * n + nv + a] = row[i];          /* K[nv + a, i] = A[a, i] */
        }
        if (reg)
            K[(nv + a) * n + nv + a] = -1e-10;
    }
}

/* The C key of a working set: b"C" + its int64 bytes (new reference). */
static PyObject *
make_key(const Py_ssize_t *W, Py_ssize_t k)
{
    PyObject *key = PyBytes_FromStringAndSize(NULL, 1 + k * (Py_ssize_t)sizeof(int64_t));
    if (key == NULL)
        return NULL;
    char *s = PyBytes_AS_STRING(key);
    s[0] = 'C';
    for (Py_ssize_t a = 0; a < k; a++) {
        int64_t w = (int64_t)W[a];
        memcpy(s + 1 + a * (Py_ssize_t)sizeof(int64_t), &w, sizeof(int64_t));
    }
    return key;
}

/* Solve the KKT system of W (sorted, k rows) into sol (nv + k).
 * Returns 1 solved, 0 no finite solution (the reference's None), -1 Python error. */
static int
kkt_solve(Prob *p, const Py_ssize_t *W, Py_ssize_t k, double *sol, int top)
{
    Py_ssize_t nv = p->nv;
    if (p->cache != NULL && k) {
        if (!cache_m(p))
            return -1;
        Py_ssize_t m = p->m;
        if (top && W[0] < m && m <= W[k - 1]) {
            /* rows of G whose variables the box rows of W all fix: solved without them,
             * multiplier 0 (a band row clipped to the reachable extreme, build_qp) */
            Py_ssize_t nb = 0;
            while (nb < k && W[nb] < m)
                nb++;
            if (!cache_supp(p))
                return -1;
            memset(p->fixed, 0, (size_t)nv);
            for (Py_ssize_t a = nb; a < k; a++)
                p->fixed[(W[a] - m) % nv] = 1;
            const unsigned char *supp = (const unsigned char *)p->supp.buf;
            int any_dep = 0;
            for (Py_ssize_t a = 0; a < k; a++) {
                int dep = 0;
                if (a < nb) {
                    const unsigned char *s = supp + W[a] * nv;
                    dep = 1;
                    for (Py_ssize_t j = 0; j < nv; j++) {
                        if (s[j] && !p->fixed[j]) {
                            dep = 0;
                            break;
                        }
                    }
                }
                p->keep[a] = (unsigned char)!dep;
                any_dep |= dep;
            }
            if (any_dep) {
                Py_ssize_t kr = 0;
                for (Py_ssize_t a = 0; a < k; a++)
                    if (p->keep[a])
                        p->Wr[kr++] = W[a];
                /* the reduced set has no dependent row left (the same box rows fix the
                 * same variables), so one level, as the reference's recursion */
                int rc = kkt_solve(p, p->Wr, kr, p->sol2, 0);
                if (rc <= 0)
                    return rc;
                memcpy(sol, p->sol2, (size_t)nv * sizeof(double));
                Py_ssize_t b = 0;
                for (Py_ssize_t a = 0; a < k; a++)
                    sol[nv + a] = p->keep[a] ? p->sol2[nv + b++] : 0.0;
                return 1;
            }
        }
    }
    Py_ssize_t n = nv + k;
    double *rhs = sol;
    for (Py_ssize_t i = 0; i < nv; i++)
        rhs[i] = -p->q[i];
    for (Py_ssize_t a = 0; a < k; a++)
        rhs[nv + a] = p->hC[W[a]];

    PyObject *key = NULL;
    if (p->cache != NULL) {
        key = make_key(W, k);
        if (key == NULL)
            return -1;
        PyObject *old = PyDict_GetItemString(p->cache, "key");
        PyObject *lu = PyDict_GetItemString(p->cache, "lu");
        if (old != NULL && PyBytes_Check(old)) {
            int eq = PyObject_RichCompareBool(old, key, Py_EQ);
            if (eq < 0) {
                Py_DECREF(key);
                return -1;
            }
            size_t need = (size_t)(n * n) * sizeof(double) + (size_t)n * sizeof(int);
            if (eq && lu != NULL && PyByteArray_Check(lu)
                    && (size_t)PyByteArray_GET_SIZE(lu) == need) {
                Py_DECREF(key);
                double *f = (double *)PyByteArray_AS_STRING(lu);
                memcpy(p->piv, f + n * n, (size_t)n * sizeof(int));
                return lu_solve(f, n, p->piv, rhs) == 0 && all_finite_sum(rhs, n);
            }
        }
        if (k) {
            if (!cache_vol(p)) {
                Py_DECREF(key);
                return -1;
            }
            const unsigned char *vol = (const unsigned char *)p->vol.buf;
            for (Py_ssize_t a = 0; a < k; a++) {
                if (vol[W[a]]) {
                    Py_CLEAR(key);
                    break;
                }
            }
        }
    }
    build_kkt(p, W, k, 0);
    if (lu_factor(p->K, n, p->piv) != 0) {
        /* dependent rows W: the primal part is still unique (P > 0); -1e-10 on the
         * multiplier diagonal makes K quasi-definite (see the reference _kkt_solve_py) */
        build_kkt(p, W, k, 1);
        if (lu_factor(p->K, n, p->piv) != 0) {
            Py_XDECREF(key);
            return 0;
        }
    }
    if (lu_solve(p->K, n, p->piv, rhs) != 0 || !all_finite_sum(rhs, n)) {
        Py_XDECREF(key);
        return 0;
    }
    if (key != NULL) {
        size_t nk = (size_t)(n * n) * sizeof(double);
        PyObject *lu = PyByteArray_FromStringAndSize(
            NULL, (Py_ssize_t)(nk + (size_t)n * sizeof(int)));
        if (lu == NULL) {
            Py_DECREF(key);
            return -1;
        }
        char *s = PyByteArray_AS_STRING(lu);
        memcpy(s, p->K, nk);
        memcpy(s + nk, p->piv, (size_t)n * sizeof(int));
        int bad = PyDict_SetItemString(p->cache, "key", key) < 0
                  || PyDict_SetItemString(p->cache, "lu", lu) < 0;
        Py_DECREF(key);
        Py_DECREF(lu);
        if (bad)
            return -1;
    }
    return 1;
}

/* ------------------------------------------------------------------ entry points */

/* The checked input arrays of both entry points. */
typedef struct {
    Py_buffer P, q, C, hC, W;
    int held;                   /* how many of them are held, in this order: q P C hC W */
    Py_ssize_t nv, mc, k;
    Py_ssize_t *Wbuf;           /* a copy of W with room for `extra` more rows */
    PyObject *cache;            /* dict or NULL (borrowed) */
} Operands;

static void
operands_release(Operands *o)
{
    if (o->held >= 5)
        PyBuffer_Release(&o->W);
    if (o->held >= 4)
        PyBuffer_Release(&o->hC);
    if (o->held >= 3)
        PyBuffer_Release(&o->C);
    if (o->held >= 2)
        PyBuffer_Release(&o->P);
    if (o->held >= 1)
        PyBuffer_Release(&o->q);
    o->held = 0;
    PyMem_Free(o->Wbuf);
    o->Wbuf = NULL;
}

/* Check P (nv, nv), q (nv,), C (mc, nv), hC (mc,) float64, W strictly increasing int64
 * rows of C, cache dict or None. 0 with an exception set (o released). */
static int
operands_get(Operands *o, PyObject *oP, PyObject *oq, PyObject *oC, PyObject *ohC,
             PyObject *oW, PyObject *ocache, Py_ssize_t extra)
{
    memset(o, 0, sizeof(*o));
    if (ocache != Py_None && !PyDict_Check(ocache)) {
        PyErr_SetString(PyExc_TypeError, "cache must be a dict or None");
        return 0;
    }
    o->cache = ocache == Py_None ? NULL : ocache;
    Py_ssize_t any[1] = {-1};
    if (!get_buf(oq, &o->q, 'd', 1, any, 0, "q"))
        goto fail;
    o->held = 1;
    o->nv = o->q.shape[0];
    Py_ssize_t dP[2] = {o->nv, o->nv};
    if (!get_buf(oP, &o->P, 'd', 2, dP, 0, "P"))
        goto fail;
    o->held = 2;
    Py_ssize_t dC[2] = {-1, o->nv};
    if (!get_buf(oC, &o->C, 'd', 2, dC, 0, "C"))
        goto fail;
    o->held = 3;
    o->mc = o->C.shape[0];
    Py_ssize_t dh[1] = {o->mc};
    if (!get_buf(ohC, &o->hC, 'd', 1, dh, 0, "hC"))
        goto fail;
    o->held = 4;
    if (!get_buf(oW, &o->W, 'i', 1, any, 0, "W"))
        goto fail;
    o->held = 5;
    o->k = o->W.shape[0];
    if (o->k > o->mc) {
        PyErr_Format(PyExc_ValueError, "W has %zd rows, C only %zd", o->k, o->mc);
        goto fail;
    }
    o->Wbuf = PyMem_Malloc((size_t)(o->k + extra) * sizeof(Py_ssize_t) + 1);
    if (o->Wbuf == NULL) {
        PyErr_NoMemory();
        goto fail;
    }
    const int64_t *Win = (const int64_t *)o->W.buf;
    for (Py_ssize_t a = 0; a < o->k; a++) {
        if (Win[a] < 0 || Win[a] >= o->mc || (a && Win[a] <= Win[a - 1])) {
            PyErr_SetString(PyExc_ValueError,
                            "W must be strictly increasing row indices of C");
            goto fail;
        }
        o->Wbuf[a] = (Py_ssize_t)Win[a];
    }
    return 1;
fail:
    operands_release(o);
    return 0;
}

static void
prob_release(Prob *p)
{
    if (p->have_supp)
        PyBuffer_Release(&p->supp);
    if (p->have_vol)
        PyBuffer_Release(&p->vol);
    p->have_supp = p->have_vol = 0;
    PyMem_Free(p->K);
    PyMem_Free(p->rhs);
    PyMem_Free(p->piv);
    PyMem_Free(p->Wr);
    PyMem_Free(p->fixed);
    PyMem_Free(p->keep);
    PyMem_Free(p->sol2);
    p->K = p->rhs = p->sol2 = NULL;
    p->piv = NULL;
    p->Wr = NULL;
    p->fixed = p->keep = NULL;
}

/* The problem of o with workspace for working sets of up to kmax rows (0: no memory;
 * prob_release in any case). */
static int
prob_init(Prob *p, const Operands *o, Py_ssize_t kmax)
{
    memset(p, 0, sizeof(*p));
    p->nv = o->nv;
    p->mc = o->mc;
    p->P = o->P.buf;
    p->q = o->q.buf;
    p->C = o->C.buf;
    p->hC = o->hC.buf;
    p->cache = o->cache;
    Py_ssize_t n = p->nv + kmax;
    p->K = PyMem_Malloc((size_t)(n * n) * sizeof(double) + 1);
    p->rhs = PyMem_Malloc((size_t)n * sizeof(double) + 1);
    p->piv = PyMem_Malloc((size_t)n * sizeof(int) + 1);
    p->Wr = PyMem_Malloc((size_t)kmax * sizeof(Py_ssize_t) + 1);
    p->fixed = PyMem_Malloc((size_t)p->nv + 1);
    p->keep = PyMem_Malloc((size_t)kmax + 1);
    p->sol2 = PyMem_Malloc((size_t)n * sizeof(double) + 1);
    if (!p->K || !p->rhs || !p->piv || !p->Wr || !p->fixed || !p->keep || !p->sol2) {
        PyErr_NoMemory();
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(active_set_solve_doc,
"active_set_solve(P, q, C, hC, W, rounds, feas, tol, cache, x, lam, W_out, r) -> int\n\n"
"The active-set loop of exocli.mpc._active_set_solve_py (same certificate and rules).\n"
"P (nv, nv), q (nv,), C (mc, nv), hC (mc,): float64, C-contiguous; W: strictly\n"
"increasing int64 rows of C; cache: dict (see mpc._kkt_solve_py) or None. Outputs\n"
"(written): x (nv,), lam (mc + rounds,), W_out (mc + rounds,) int64, r (mc,). Returns k,\n"
"the size of the final working set (lam[:k], W_out[:k]), or -1 when no certified point\n"
"was found.");

static PyObject *
kkt_active_set_solve(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *oP, *oq, *oC, *ohC, *oW, *ocache, *ox, *olam, *oWo, *or;
    Py_ssize_t rounds;
    double feas, tol;
    if (!PyArg_ParseTuple(args, "OOOOOnddOOOOO:active_set_solve", &oP, &oq, &oC, &ohC, &oW,
                          &rounds, &feas, &tol, &ocache, &ox, &olam, &oWo, &or))
        return NULL;
    if (rounds < 0) {
        PyErr_SetString(PyExc_ValueError, "rounds must be >= 0");
        return NULL;
    }
    Operands o;
    if (!operands_get(&o, oP, oq, oC, ohC, oW, ocache, rounds))
        return NULL;
    Py_ssize_t nv = o.nv, mc = o.mc, k = o.k;
    Py_buffer bx, blam, bWo, br;
    int held = 0;
    PyObject *ret = NULL;
    Py_ssize_t dx[1] = {nv}, dl[1] = {mc + rounds}, dr[1] = {mc};
    if (!get_buf(ox, &bx, 'd', 1, dx, 1, "x"))
        goto done;
    held = 1;
    if (!get_buf(olam, &blam, 'd', 1, dl, 1, "lam"))
        goto done;
    held = 2;
    if (!get_buf(oWo, &bWo, 'i', 1, dl, 1, "W_out"))
        goto done;
    held = 3;
    if (!get_buf(or, &br, 'd', 1, dr, 1, "r"))
        goto done;
    held = 4;

    Py_ssize_t kmax = k + rounds;
    if (kmax > mc)
        kmax = mc;  /* W holds distinct rows */
    Prob p;
    double *sol = NULL;
    if (!prob_init(&p, &o, kmax)
            || (sol = PyMem_Malloc((size_t)(nv + kmax) * sizeof(double) + 1)) == NULL) {
        if (!PyErr_Occurred())
            PyErr_NoMemory();
        prob_release(&p);
        goto done;
    }
    Py_ssize_t *W = o.Wbuf;
    double *x = bx.buf, *lam = blam.buf, *r = br.buf;
    Py_ssize_t result = -1;
    int err = 0;
    for (Py_ssize_t it = 0; it <= rounds; it++) {
        int rc = kkt_solve(&p, W, k, sol, 1);
        if (rc < 0) {
            err = 1;
            break;
        }
        if (rc == 0)
            break;
        memcpy(x, sol, (size_t)nv * sizeof(double));
        memcpy(lam, sol + nv, (size_t)k * sizeof(double));
        /* r = C x - hC, every row (W too: a regularised solution may miss them) */
        Py_ssize_t nviol = 0;
        for (Py_ssize_t row = 0; row < mc; row++) {
            const double *c = p.C + row * nv;
            double s = 0.0;
            for (Py_ssize_t j = 0; j < nv; j++)
                s += c[j] * x[j];
            r[row] = s - p.hC[row];
            nviol += r[row] > feas;
        }
        /* numpy's argmax: the first largest, a NaN before everything */
        Py_ssize_t i = 0;
        for (Py_ssize_t row = 1; row < mc && !isnan(r[i]); row++)
            if (r[row] > r[i] || isnan(r[row]))
                i = row;
        Py_ssize_t j = -1, nneg = 0;
        for (Py_ssize_t a = 0; a < k; a++) {
            if (j < 0 || lam[a] < lam[j])
                j = a;
            nneg += lam[a] < -tol;
        }
        int negative = j >= 0 && lam[j] < -tol;
        double ri = mc ? r[i] : -INFINITY;
        if (ri <= feas && !negative) {
            result = k;
            break;
        }
        if (it == 0 && nviol + nneg > 2 * rounds)
            break;  /* far from this working set: leave it to the caller's solver */
        Py_ssize_t pos = 0;  /* searchsorted(W, i), left */
        while (pos < k && W[pos] < i)
            pos++;
        if (ri > feas && pos < k && W[pos] == i)
            break;  /* a row of W is violated (dependent) */
        if (it == rounds)
            break;
        if (negative) {  /* the most negative multiplier leaves W ... */
            memmove(W + j, W + j + 1, (size_t)(k - j - 1) * sizeof(Py_ssize_t));
            k--;
        } else {  /* ... else the most violated row enters it */
            if (k >= kmax)
                break;  /* only with a NaN residual (i already in W) */
            memmove(W + pos + 1, W + pos, (size_t)(k - pos) * sizeof(Py_ssize_t));
            W[pos] = i;
            k++;
        }
    }
    if (result >= 0)
        memcpy(bWo.buf, W, (size_t)result * sizeof(Py_ssize_t));
    PyMem_Free(sol);
    prob_release(&p);
    if (!err)
        ret = PyLong_FromSsize_t(result);

done:
    if (held >= 4)
        PyBuffer_Release(&br);
    if (held >= 3)
        PyBuffer_Release(&bWo);
    if (held >= 2)
        PyBuffer_Release(&blam);
    if (held >= 1)
        PyBuffer_Release(&bx);
    operands_release(&o);
    return ret;
}

PyDoc_STRVAR(kkt_solve_doc,
"kkt_solve(P, q, C, hC, W, cache, sol) -> bool\n\n"
"One KKT solve of exocli.mpc._kkt_solve_py (tests): writes [x, lambda] into sol\n"
"(nv + len(W),), False when the solution is not finite (the reference's None).");

static PyObject *
kkt_kkt_solve(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *oP, *oq, *oC, *ohC, *oW, *ocache, *osol;
    if (!PyArg_ParseTuple(args, "OOOOOOO:kkt_solve", &oP, &oq, &oC, &ohC, &oW, &ocache,
                          &osol))
        return NULL;
    Operands o;
    if (!operands_get(&o, oP, oq, oC, ohC, oW, ocache, 0))
        return NULL;
    PyObject *ret = NULL;
    Py_buffer bs;
    Py_ssize_t ds[1] = {o.nv + o.k};
    if (get_buf(osol, &bs, 'd', 1, ds, 1, "sol")) {
        Prob p;
        if (prob_init(&p, &o, o.k)) {
            int rc = kkt_solve(&p, o.Wbuf, o.k, bs.buf, 1);
            if (rc >= 0)
                ret = PyBool_FromLong(rc);
        }
        prob_release(&p);
        PyBuffer_Release(&bs);
    }
    operands_release(&o);
    return ret;
}

static PyMethodDef kktcore_methods[] = {
    {"active_set_solve", kkt_active_set_solve, METH_VARARGS, active_set_solve_doc},
    {"kkt_solve", kkt_kkt_solve, METH_VARARGS, kkt_solve_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef kktcore_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "exocli._kktcore",
    .m_doc = "The active-set loop of the MPC's KKT certificate (see exocli/mpc.py).",
    .m_size = -1,
    .m_methods = kktcore_methods,
};

/* The function pointer of scipy.linalg.cython_lapack's capsule `name` (0: exception). */
static void *
lapack_function(PyObject *capi, const char *name)
{
    PyObject *cap = PyDict_GetItemString(capi, name);  /* borrowed */
    if (cap == NULL || !PyCapsule_CheckExact(cap)) {
        PyErr_Format(PyExc_ImportError, "scipy.linalg.cython_lapack has no %s", name);
        return NULL;
    }
    return PyCapsule_GetPointer(cap, PyCapsule_GetName(cap));
}

PyMODINIT_FUNC
PyInit__kktcore(void)
{
    PyObject *lap = PyImport_ImportModule("scipy.linalg.cython_lapack");
    if (lap == NULL)
        return NULL;
    PyObject *capi = PyObject_GetAttrString(lap, "__pyx_capi__");
    Py_DECREF(lap);
    if (capi == NULL)
        return NULL;
    if (!PyDict_Check(capi)) {
        Py_DECREF(capi);
        PyErr_SetString(PyExc_ImportError,
                        "scipy.linalg.cython_lapack.__pyx_capi__ is not a dict");
        return NULL;
    }
    /* object to function pointer through memcpy (POSIX guarantees the representation) */
    void *f = lapack_function(capi, "dgetrf");
    void *g = f ? lapack_function(capi, "dgetrs") : NULL;
    Py_DECREF(capi);
    if (f == NULL || g == NULL)
        return NULL;
    memcpy(&lapack_dgetrf, &f, sizeof(f));
    memcpy(&lapack_dgetrs, &g, sizeof(g));
    return PyModule_Create(&kktcore_module);
}
