/* ctpdc._kernels: the post-processing of factorize's hot path in one call each.
 *
 * On a 2-joint arm one factorize call makes about 22 Pinocchio calls of 1.3 us;
 * gathering their results, the two quadrature sums, the error estimate and the
 * identity residual took about 20 numpy/Python operations of 0.3-1 us. These two
 * functions do that arithmetic in C on the buffers Python already holds (buffer
 * protocol only, no numpy C API). ctpdc.dynamics falls back to numpy when
 * this module is not built; tests compare both paths. verify uses the same module:
 * theta_box gathers θ and its excursion beyond the box, and positive_definite,
 * schur_definite and spd_solve do its small-matrix tests and solves, where numpy's
 * per-matrix LAPACK calls cost more in overhead than in arithmetic; a controller step uses
 * step_rows (its inputs into its work rows, with the size that picks its node count; segment_size
 * the size alone), unit_rows (its θ and domain rows), affine_apply (u = F(θ) ē without F),
 * exact_step (its θ corrected to an exact factorization, on exact_plan's validated layout) and
 * inner_torque (its inner law with the damping); step_plan, step_load and step_finish are the same
 * arithmetic fused around the step's Pinocchio calls, on buffers acquired once (the plan).
 * Arithmetic only:
 * nothing here calls Python (the loops of Pinocchio calls are ctpdc.dynamics').
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#if defined(__GNUC__) || defined(__clang__)
#define ALWAYS_INLINE static inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE static inline
#endif

/* A C-contiguous buffer of doubles of n items, or NULL with an exception. */
static const double *doubles(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *what) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return NULL;
    if (view->itemsize != (Py_ssize_t)sizeof(double) || view->format == NULL || strcmp(view->format, "d") != 0 ||
        (n >= 0 && view->len != n * (Py_ssize_t)sizeof(double))) {
        PyErr_Format(PyExc_ValueError, "_kernels: %s must hold %zd float64 values", what, n);
        PyBuffer_Release(view);
        return NULL;
    }
    return (const double *)view->buf;
}

/* Acquire the buffers of args[0..count) into bufs: C-contiguous, 8-byte items, int64 where bit k of
 * ``ints`` is set and float64 elsewhere, writable where bit k of ``writable`` is set. Returns how
 * many are held (release them); fewer than count with an exception naming ``what``. */
static int acquire(PyObject *const *args, Py_buffer *bufs, int count, unsigned ints, unsigned writable,
                   const char *what) {
    for (int k = 0; k < count; k++) {
        if (PyObject_GetBuffer(args[k], &bufs[k], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                                      ((writable >> k) & 1 ? PyBUF_WRITABLE : 0)) < 0)
            return k;
        const char *f = bufs[k].format;
        int ok = bufs[k].itemsize == 8 && f != NULL &&
                 ((ints >> k) & 1 ? strcmp(f, "q") == 0 || strcmp(f, "l") == 0 : strcmp(f, "d") == 0);
        if (!ok) {
            PyErr_Format(PyExc_ValueError, "%s: float64 arrays (and int64 indices) expected", what);
            return k + 1;
        }
    }
    return count;
}

/* o[j] += w a[j], j < L: one node's record into a rule's sum (rule_sums' and step_finish's loop). */
ALWAYS_INLINE void add_scaled(double *o, double w, const double *a, Py_ssize_t L) {
    for (Py_ssize_t j = 0; j < L; j++)
        o[j] += w * a[j];
}

/* rule_sums(views, W, out, L) -> tuple of max |out[i, :]|
 *
 * views: list of 2T memoryviews of L doubles, node k's records a_k = views[2k], b_k = views[2k + 1]
 * W: (r, T) float64, C order; out: writable (r, 2L) float64, C order:
 * out[i, :L] = sum_k W[i, k] a_k, out[i, L:] = sum_k W[i, k] b_k. NaN propagates to the maxima. */
static PyObject *rule_sums(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4 || !PyList_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "rule_sums(views: list, W, out, L: int)");
        return NULL;
    }
    Py_ssize_t L = PyLong_AsSsize_t(args[3]);
    if (L == -1 && PyErr_Occurred())
        return NULL;
    Py_ssize_t nv = PyList_GET_SIZE(args[0]);
    if (L <= 0 || nv <= 0 || nv % 2) {
        PyErr_SetString(PyExc_ValueError, "rule_sums: L must be positive and views hold pairs");
        return NULL;
    }
    Py_ssize_t T = nv / 2;
    Py_buffer wb, ob;
    const double *W = doubles(args[1], &wb, -1, 0, "W");
    if (W == NULL)
        return NULL;
    Py_ssize_t r = wb.len / (Py_ssize_t)sizeof(double) / T;
    if (r <= 0 || r * T * (Py_ssize_t)sizeof(double) != wb.len) {
        PyErr_SetString(PyExc_ValueError, "rule_sums: W must have shape (r, T) for T = len(views) / 2");
        PyBuffer_Release(&wb);
        return NULL;
    }
    double *out = (double *)doubles(args[2], &ob, r * 2 * L, 1, "out");
    if (out == NULL) {
        PyBuffer_Release(&wb);
        return NULL;
    }
    PyObject *res = NULL;
    for (Py_ssize_t j = 0; j < r * 2 * L; j++)
        out[j] = 0.0;
    for (Py_ssize_t k = 0; k < nv; k++) {
        PyObject *mv = PyList_GET_ITEM(args[0], k);
        if (!PyMemoryView_Check(mv)) {
            PyErr_SetString(PyExc_TypeError, "rule_sums: views must be memoryviews");
            goto done;
        }
        Py_buffer *v = PyMemoryView_GET_BUFFER(mv);
        if (v->len != L * (Py_ssize_t)sizeof(double) || !PyBuffer_IsContiguous(v, 'C')) {
            PyErr_SetString(PyExc_ValueError, "rule_sums: every view must be L contiguous float64 values");
            goto done;
        }
        const double *a = (const double *)v->buf;
        Py_ssize_t off = (k % 2) * L, node = k / 2;
        for (Py_ssize_t i = 0; i < r; i++)
            add_scaled(out + i * 2 * L + off, W[i * T + node], a, L);
    }
    res = PyTuple_New(r);
    if (res == NULL)
        goto done;
    for (Py_ssize_t i = 0; i < r; i++) {
        double m = 0.0;
        const double *o = out + i * 2 * L;
        for (Py_ssize_t j = 0; j < 2 * L; j++) {
            double x = fabs(o[j]);
            if (x > m || x != x)
                m = x;
            if (m != m)
                break;
        }
        PyObject *f = PyFloat_FromDouble(m);
        if (f == NULL) {
            Py_CLEAR(res);
            goto done;
        }
        PyTuple_SET_ITEM(res, i, f);
    }
done:
    PyBuffer_Release(&wb);
    PyBuffer_Release(&ob);
    return res;
}

/* residual(b, dx, tau_d, tau, dN) -> ||dN - N1 dq - N2 dv||_2, with dN = tau_d - tau written
 *
 * b: (2 n^2,) = (vec N1, vec N2), rows first; dx: (2n,) = (dq, dv); tau_d, tau: (n,); dN: writable (n,). */
static PyObject *residual(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "residual(b, dx, tau_d, tau, dN)");
        return NULL;
    }
    Py_buffer bb, xb, tdb, tb, db;
    const double *td = doubles(args[2], &tdb, -1, 0, "tau_d");
    if (td == NULL)
        return NULL;
    Py_ssize_t n = tdb.len / (Py_ssize_t)sizeof(double);
    const double *b = NULL, *dx = NULL, *t = NULL;
    double *dN = NULL;
    PyObject *res = NULL;
    if ((b = doubles(args[0], &bb, 2 * n * n, 0, "b")) == NULL)
        goto fail_b;
    if ((dx = doubles(args[1], &xb, 2 * n, 0, "dx")) == NULL)
        goto fail_x;
    if ((t = doubles(args[3], &tb, n, 0, "tau")) == NULL)
        goto fail_t;
    if ((dN = (double *)doubles(args[4], &db, n, 1, "dN")) == NULL)
        goto fail_d;
    double scale = 0.0, sum = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double d = td[i] - t[i], s = d;
        dN[i] = d;
        const double *r1 = b + i * n, *r2 = b + n * n + i * n;
        for (Py_ssize_t j = 0; j < n; j++)
            s -= r1[j] * dx[j] + r2[j] * dx[n + j];
        /* scaled sum of squares, as hypot: no overflow */
        double a = fabs(s);
        if (a > scale) {
            sum = 1.0 + sum * (scale / a) * (scale / a);
            scale = a;
        } else if (a > 0.0 || a != a) {
            sum += (a / scale) * (a / scale);
        }
    }
    res = PyFloat_FromDouble(scale * sqrt(sum));
    PyBuffer_Release(&db);
fail_d:
    PyBuffer_Release(&tb);
fail_t:
    PyBuffer_Release(&xb);
fail_x:
    PyBuffer_Release(&bb);
fail_b:
    PyBuffer_Release(&tdb);
    return res;
}

/* theta_box(NN, idx, scale, c, lo, hi, inv_span, theta, excess): the scheduled parameters
 * theta[b, k] = NN[b, idx[k]] * scale[k] + c[k] and, per state, their largest excursion beyond
 * the box, excess[b] = max over k of max(theta - hi, lo - theta)[k] * inv_span[k] (<= 0 exactly
 * inside; NaN if some theta is NaN), in one pass: numpy's gather and five array operations.
 * NN: (B, W) float64; idx: (p,) int64, 0 <= idx < W; scale, c, lo, hi, inv_span: (p,) float64;
 * theta: writable (B, p) float64; excess: writable (B,) float64; C order. p >= 1. */
static PyObject *theta_box(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "theta_box(NN, idx, scale, c, lo, hi, inv_span, theta, excess)");
        return NULL;
    }
    Py_buffer bufs[9];
    int held = 0;
    PyObject *res = NULL;
    if ((held = acquire(args, bufs, 9, 0x2u, 0x180u, "theta_box")) < 9)
        goto done;
    Py_ssize_t p = bufs[1].len / 8, B = bufs[8].len / 8;
    Py_ssize_t W = (B > 0 && p > 0) ? bufs[0].len / 8 / B : 0;
    int shapes = p > 0 && B > 0 && W > 0 && bufs[0].len == B * W * 8 && bufs[7].len == B * p * 8;
    for (int k = 2; k < 7; k++)
        shapes = shapes && bufs[k].len == p * 8;
    if (!shapes) {
        PyErr_SetString(PyExc_ValueError, "theta_box: NN (B, W), idx and the bounds (p,), theta (B, p), excess (B,)");
        goto done;
    }
    const long long *idx = bufs[1].buf;
    for (Py_ssize_t k = 0; k < p; k++)
        if (idx[k] < 0 || idx[k] >= W) {
            PyErr_SetString(PyExc_ValueError, "theta_box: idx out of range");
            goto done;
        }
    const double *NN = bufs[0].buf, *scale = bufs[2].buf, *c = bufs[3].buf, *lo = bufs[4].buf,
                 *hi = bufs[5].buf, *inv = bufs[6].buf;
    double *theta = bufs[7].buf, *excess = bufs[8].buf;
    for (Py_ssize_t b = 0; b < B; b++) {
        const double *row = NN + b * W;
        double *t = theta + b * p;
        double worst = -INFINITY;
        int nan = 0;
        for (Py_ssize_t k = 0; k < p; k++) {
            const double x = row[idx[k]] * scale[k] + c[k];
            t[k] = x;
            const double up = x - hi[k], down = lo[k] - x;
            const double e = (up > down ? up : down) * inv[k];
            nan |= x != x;
            worst = e > worst ? e : worst;
        }
        excess[b] = nan ? NAN : worst;
    }
    res = Py_None;
    Py_INCREF(res);
done:
    for (int k = 0; k < held; k++)
        PyBuffer_Release(&bufs[k]);
    return res;
}

/* A C-contiguous float64 stack (B, d, d) (or one (d, d) matrix, B = 1), or NULL with an exception. */
static const double *square_stack(PyObject *obj, Py_buffer *view, Py_ssize_t *B, Py_ssize_t *d, const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    const int k = view->ndim == 2; /* a (d, d) matrix: a stack of one */
    if ((view->ndim != 3 && !k) || view->shape[1 - k] != view->shape[2 - k] ||
        view->itemsize != (Py_ssize_t)sizeof(double) || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "_kernels: %s must be a (B, d, d) or (d, d) float64 array", what);
        PyBuffer_Release(view);
        return NULL;
    }
    *B = k ? 1 : view->shape[0];
    *d = view->shape[1 - k];
    return (const double *)view->buf;
}

/* A writable C-contiguous bool array of n items, or NULL with an exception. */
static unsigned char *bools(PyObject *obj, Py_buffer *view, Py_ssize_t n) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0)
        return NULL;
    if (view->itemsize != 1 || view->format == NULL || strcmp(view->format, "?") != 0 || view->len != n) {
        PyErr_Format(PyExc_ValueError, "_kernels: ok must be a writable bool array of %zd items", n);
        PyBuffer_Release(view);
        return NULL;
    }
    return (unsigned char *)view->buf;
}

/* Cholesky A = L L^T of the symmetric d x d matrix A (lower triangle read) into L (d x d,
 * lower), with 1 / l_jj stored on the diagonal (the elimination never reads it back; the
 * solves multiply by it): 1 if every pivot is > 0 (A positive definite), else 0. NaN fails. */
static int cholesky(const double *A, double *L, Py_ssize_t d) {
    for (Py_ssize_t j = 0; j < d; j++) {
        double s = A[j * d + j];
        for (Py_ssize_t k = 0; k < j; k++)
            s -= L[j * d + k] * L[j * d + k];
        if (!(s > 0.0))
            return 0;
        double r = 1.0 / sqrt(s);
        L[j * d + j] = r;
        for (Py_ssize_t i = j + 1; i < d; i++) {
            double t = A[i * d + j];
            for (Py_ssize_t k = 0; k < j; k++)
                t -= L[i * d + k] * L[j * d + k];
            L[i * d + j] = t * r;
        }
    }
    return 1;
}

/* Matrices per block of the definiteness tests: their arithmetic runs across LANES matrices,
 * element by element, as loops of independent operations that the compiler turns into
 * vector instructions (a 7 x 7 test alone is chains of dependent multiply-adds and divisions). */
#define LANES 8

/* Symmetric elimination without pivoting of LANES d x d matrices at once, A[i * d + j][s] the
 * lower triangle of matrix s (overwritten): good[s] = every pivot of matrix s is > 0 (it is
 * positive definite; the pivots are Cholesky's squared). NaN fails. A lane that fails goes on
 * computing garbage that no other lane reads. */
ALWAYS_INLINE void eliminate_lanes(double (*restrict A)[LANES], Py_ssize_t d, int good[LANES]) {
    for (Py_ssize_t s = 0; s < LANES; s++)
        good[s] = 1;
    for (Py_ssize_t j = 0; j < d; j++) {
        double inv[LANES];
        for (Py_ssize_t s = 0; s < LANES; s++) {
            const double piv = A[j * d + j][s];
            good[s] &= piv > 0.0;
            inv[s] = 1.0 / piv;
        }
        for (Py_ssize_t i = j + 1; i < d; i++) {
            double f[LANES];
            for (Py_ssize_t s = 0; s < LANES; s++)
                f[s] = A[i * d + j][s] * inv[s];
            for (Py_ssize_t k = j + 1; k <= i; k++)
                for (Py_ssize_t s = 0; s < LANES; s++)
                    A[i * d + k][s] -= f[s] * A[k * d + j][s];
        }
    }
}

/* ok[b] for B symmetric d x d matrices S (lower triangles read), LANES at a time; work: d d
 * LANES doubles. The lanes past B of the last block hold the identity. */
ALWAYS_INLINE void definite_stack(const double *S, unsigned char *ok, Py_ssize_t B, Py_ssize_t d, double *work) {
    double(*restrict A)[LANES] = (double(*)[LANES])work;
    for (Py_ssize_t b0 = 0; b0 < B; b0 += LANES) {
        const Py_ssize_t nb = B - b0 < LANES ? B - b0 : LANES;
        for (Py_ssize_t s = 0; s < LANES; s++) {
            const double *m = S + (b0 + (s < nb ? s : 0)) * d * d;
            for (Py_ssize_t i = 0; i < d; i++)
                for (Py_ssize_t j = 0; j <= i; j++)
                    A[i * d + j][s] = s < nb ? m[i * d + j] : (double)(i == j);
        }
        int good[LANES];
        eliminate_lanes(A, d, good);
        for (Py_ssize_t s = 0; s < nb; s++)
            ok[b0 + s] = (unsigned char)good[s];
    }
}

/* positive_definite(S, ok): ok[i] = the symmetric S_i has a Cholesky factorization (every
 * pivot of the elimination > 0), LANES matrices at a time.
 * S: (B, d, d) float64, C order (lower triangles read); ok: writable (B,) bool. */
static PyObject *positive_definite(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "positive_definite(S, ok)");
        return NULL;
    }
    Py_buffer sb, ob;
    Py_ssize_t B, d;
    const double *S = square_stack(args[0], &sb, &B, &d, "S");
    if (S == NULL)
        return NULL;
    unsigned char *ok = bools(args[1], &ob, B);
    if (ok == NULL) {
        PyBuffer_Release(&sb);
        return NULL;
    }
    double *work = PyMem_Malloc((size_t)(d * d > 0 ? d * d : 1) * LANES * sizeof(double));
    if (work == NULL) {
        PyBuffer_Release(&sb);
        PyBuffer_Release(&ob);
        return PyErr_NoMemory();
    }
    /* verify's sizes as constants, so that the compiler unrolls the small loops */
    if (d == 4)
        definite_stack(S, ok, B, 4, work);
    else if (d == 6)
        definite_stack(S, ok, B, 6, work);
    else if (d == 7)
        definite_stack(S, ok, B, 7, work);
    else
        definite_stack(S, ok, B, d, work);
    PyMem_Free(work);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&ob);
    Py_RETURN_NONE;
}

/* A float64 (B, n, n) buffer with any strides (a view such as N[:, 0]), or -1 with an exception. */
static int strided_square(PyObject *obj, Py_buffer *view, Py_ssize_t B, Py_ssize_t n, const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0)
        return -1;
    if (view->ndim != 3 || view->shape[0] != B || view->shape[1] != n || view->shape[2] != n ||
        view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "spd_solve: %s must be float64 (B, n, n) like M", what);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* x (n, c) row-major := M^-1 x in place, M = L L^T with L from cholesky() (its diagonal holds 1 / L_ii):
 * L y = x row by row, then L^T x = y. */
static void cholesky_solve(const double *L, double *x, Py_ssize_t n, Py_ssize_t c) {
    for (Py_ssize_t i = 0; i < n; i++) {
        double *xi = x + i * c;
        for (Py_ssize_t q = 0; q < i; q++) {
            const double l = L[i * n + q], *xq = x + q * c;
            for (Py_ssize_t j = 0; j < c; j++)
                xi[j] -= l * xq[j];
        }
        const double r = L[i * n + i];
        for (Py_ssize_t j = 0; j < c; j++)
            xi[j] *= r;
    }
    for (Py_ssize_t i = n - 1; i >= 0; i--) {
        double *xi = x + i * c;
        for (Py_ssize_t q = i + 1; q < n; q++) {
            const double l = L[q * n + i], *xq = x + q * c;
            for (Py_ssize_t j = 0; j < c; j++)
                xi[j] -= l * xq[j];
        }
        const double r = L[i * n + i];
        for (Py_ssize_t j = 0; j < c; j++)
            xi[j] *= r;
    }
}

/* spd_solve(M, K, out[, N1, N2]) -> bool: out_i = M_i^-1 K_i for symmetric positive definite
 * M_i, or with N1, N2 given out_i = M_i^-1 (K_i - [N1_i N2_i]) (verify's loop blocks
 * M^-1 (B F - [N1 N2])), by Cholesky and row-wise substitutions; False where some M_i is not
 * definite (out is then incomplete: use a general solver). M: (B, n, n); K, out: (B, n, c),
 * c = 2n with N1, N2; float64, C order; N1, N2: float64 (B, n, n), any strides. M may be one
 * (n, n) matrix for B = 1. */
static PyObject *spd_solve(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3 && nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "spd_solve(M, K, out[, N1, N2])");
        return NULL;
    }
    Py_buffer mb, kb, ob, n1b, n2b;
    int held = 0;
    Py_ssize_t B, n;
    const double *M = square_stack(args[0], &mb, &B, &n, "M");
    if (M == NULL)
        return NULL;
    PyObject *res = NULL;
    double *L = NULL;
    if (PyObject_GetBuffer(args[1], &kb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        goto done;
    held = 1;
    if (PyObject_GetBuffer(args[2], &ob, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0)
        goto done;
    held = 2;
    Py_ssize_t c = kb.ndim == 3 ? kb.shape[2] : -1;
    if (kb.ndim != 3 || ob.ndim != 3 || kb.shape[0] != B || kb.shape[1] != n || ob.shape[0] != B ||
        ob.shape[1] != n || ob.shape[2] != c || strcmp(kb.format, "d") != 0 || strcmp(ob.format, "d") != 0) {
        PyErr_SetString(PyExc_ValueError, "spd_solve: K and out must be float64 (B, n, c) for M (B, n, n)");
        goto done;
    }
    if (nargs == 5) {
        if (strided_square(args[3], &n1b, B, n, "N1") < 0)
            goto done;
        held = 3;
        if (strided_square(args[4], &n2b, B, n, "N2") < 0)
            goto done;
        held = 4;
        if (c != 2 * n) {
            PyErr_SetString(PyExc_ValueError, "spd_solve: K must be (B, n, 2n) with N1, N2");
            goto done;
        }
    }
    L = PyMem_Malloc((size_t)(n * n > 0 ? n * n : 1) * sizeof(double));
    if (L == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    const double *K = kb.buf;
    double *out = ob.buf;
    int all = 1;
    for (Py_ssize_t b = 0; b < B; b++) {
        if (!cholesky(M + b * n * n, L, n)) {
            all = 0;
            break;
        }
        const double *k = K + b * n * c;
        double *x = out + b * n * c;
        for (Py_ssize_t i = 0; i < n; i++) { /* the right-hand sides k (- [N1 N2]) */
            double *xi = x + i * c;
            const double *ki = k + i * c;
            if (held == 4) {
                const char *r1 = (const char *)n1b.buf + b * n1b.strides[0] + i * n1b.strides[1];
                const char *r2 = (const char *)n2b.buf + b * n2b.strides[0] + i * n2b.strides[1];
                for (Py_ssize_t j = 0; j < n; j++) {
                    xi[j] = ki[j] - *(const double *)(r1 + j * n1b.strides[2]);
                    xi[n + j] = ki[n + j] - *(const double *)(r2 + j * n2b.strides[2]);
                }
            } else {
                memcpy(xi, ki, (size_t)c * sizeof(double));
            }
        }
        cholesky_solve(L, x, n, c);
    }
    res = PyBool_FromLong(all);
done:
    PyMem_Free(L);
    Py_buffer *bufs[4] = {&kb, &ob, &n1b, &n2b};
    for (int h = 0; h < held; h++)
        PyBuffer_Release(bufs[h]);
    PyBuffer_Release(&mb);
    return res;
}

/* ok[b] for B matrices of schur_definite, LANES at a time; work: (2 r m + r r) LANES doubles.
 * Per block: G = E21 - V1 and Sc = E22 - V2 - V2^T (lower) read in, F = G Jit (Jit upper
 * triangular: F[i, j] = sum over k <= j), Sc -= F F^T, then eliminate_lanes. The lanes past
 * B of the last block hold zeros. */
ALWAYS_INLINE void schur_stack(const double *Jit, const double *E21, const double *E22, const double *V,
                               unsigned char *ok, Py_ssize_t B, Py_ssize_t m, Py_ssize_t r, double *work) {
    const Py_ssize_t d = m + r;
    double(*restrict G)[LANES] = (double(*)[LANES])work;
    double(*restrict F)[LANES] = (double(*)[LANES])work + r * m;
    double(*restrict Sc)[LANES] = (double(*)[LANES])work + 2 * r * m;
    for (Py_ssize_t b0 = 0; b0 < B; b0 += LANES) {
        const Py_ssize_t nb = B - b0 < LANES ? B - b0 : LANES;
        for (Py_ssize_t s = 0; s < LANES; s++) {
            const double *v = V + (b0 + (s < nb ? s : 0)) * r * d; /* rows: V1_i = v[i*d ..), V2_i = v[i*d + m ..) */
            const double z = s < nb ? 1.0 : 0.0;
            for (Py_ssize_t i = 0; i < r; i++) {
                for (Py_ssize_t k = 0; k < m; k++)
                    G[i * m + k][s] = z * (E21[i * m + k] - v[i * d + k]);
                for (Py_ssize_t j = 0; j <= i; j++)
                    Sc[i * r + j][s] = E22[i * r + j] - z * (v[i * d + m + j] + v[j * d + m + i]);
            }
        }
        for (Py_ssize_t i = 0; i < r; i++)
            for (Py_ssize_t j = 0; j < m; j++) {
                double acc[LANES] = {0.0};
                for (Py_ssize_t k = 0; k <= j; k++) {
                    const double jk = Jit[k * m + j];
                    for (Py_ssize_t s = 0; s < LANES; s++)
                        acc[s] += G[i * m + k][s] * jk;
                }
                for (Py_ssize_t s = 0; s < LANES; s++)
                    F[i * m + j][s] = acc[s];
            }
        for (Py_ssize_t i = 0; i < r; i++)
            for (Py_ssize_t j = 0; j <= i; j++) {
                double acc[LANES];
                for (Py_ssize_t s = 0; s < LANES; s++)
                    acc[s] = Sc[i * r + j][s];
                for (Py_ssize_t k = 0; k < m; k++)
                    for (Py_ssize_t s = 0; s < LANES; s++)
                        acc[s] -= F[i * m + k][s] * F[j * m + k][s];
                for (Py_ssize_t s = 0; s < LANES; s++)
                    Sc[i * r + j][s] = acc[s];
            }
        int good[LANES];
        eliminate_lanes(Sc, r, good);
        for (Py_ssize_t s = 0; s < nb; s++)
            ok[b0 + s] = (unsigned char)good[s];
    }
}

/* schur_definite(Jit, E21, E22, V, ok): ok[i] = the r x r matrix
 * E22 - V2_i - V2_i^T - F_i F_i^T, F_i = (E21 - V1_i) Jit, has a Cholesky factorization,
 * with V_i = [V1_i | V2_i] (r x m and r x r).
 * Jit: (m, m) upper triangular (J^-T for E11 = J J^T); E21: (r, m); E22: (r, r);
 * V: (B, r, m + r); all float64, C order; ok: writable (B,) bool. The Schur-complement
 * tests of ctpdc._spectra.LowRank, fused per matrix and run LANES matrices at a time. */
static PyObject *schur_definite(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "schur_definite(Jit, E21, E22, V, ok)");
        return NULL;
    }
    Py_buffer jb, e1b, e2b, vb, ob;
    PyObject *res = NULL;
    int held = 0;
    Py_buffer *bufs[5] = {&jb, &e1b, &e2b, &vb, &ob};
    for (int k = 0; k < 4; k++) {
        if (PyObject_GetBuffer(args[k], bufs[k], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
            goto done;
        held++;
        if (bufs[k]->itemsize != (Py_ssize_t)sizeof(double) || strcmp(bufs[k]->format, "d") != 0) {
            PyErr_SetString(PyExc_ValueError, "schur_definite: float64 arrays expected");
            goto done;
        }
    }
    if (jb.ndim != 2 || e1b.ndim != 2 || e2b.ndim != 2 || vb.ndim != 3) {
        PyErr_SetString(PyExc_ValueError, "schur_definite: Jit, E21, E22 are 2-D, V 3-D");
        goto done;
    }
    Py_ssize_t m = jb.shape[0], r = e1b.shape[0], B = vb.shape[0], d = m + r;
    if (jb.shape[1] != m || e1b.shape[1] != m || e2b.shape[0] != r || e2b.shape[1] != r || vb.shape[1] != r ||
        vb.shape[2] != d) {
        PyErr_SetString(PyExc_ValueError, "schur_definite: inconsistent shapes");
        goto done;
    }
    unsigned char *ok = bools(args[4], &ob, B);
    if (ok == NULL)
        goto done;
    held++;
    const double *Jit = jb.buf, *E21 = e1b.buf, *E22 = e2b.buf, *V = vb.buf;
    for (Py_ssize_t i = 1; i < m; i++)
        for (Py_ssize_t j = 0; j < i; j++)
            if (Jit[i * m + j] != 0.0) {
                PyErr_SetString(PyExc_ValueError, "schur_definite: Jit must be upper triangular");
                goto done;
            }
    double *work = PyMem_Malloc((size_t)(2 * r * m + r * r + 1) * LANES * sizeof(double));
    if (work == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    /* verify's sizes as constants, so that the compiler unrolls the small loops */
    if (m == 6 && r == 6)
        schur_stack(Jit, E21, E22, V, ok, B, 6, 6, work);
    else if (m == 7 && r == 7)
        schur_stack(Jit, E21, E22, V, ok, B, 7, 7, work);
    else
        schur_stack(Jit, E21, E22, V, ok, B, m, r, work);
    PyMem_Free(work);
    res = Py_None;
    Py_INCREF(res);
done:
    for (int k = 0; k < held; k++)
        PyBuffer_Release(bufs[k]);
    return res;
}

/* unit_rows(indptr, indices, data, x, out) -> min over i of min(out[i], 1 - out[i])
 *
 * out = R x for R in compressed-row form (R[i, indices[k]] = data[k], k in [indptr[i], indptr[i + 1])),
 * and how far inside the unit box out lies (> 0 iff every entry is strictly inside (0, 1); NaN if
 * some entry is NaN; +inf for no rows): a controller step's normalized parameters and domain
 * coordinates, and whether all are inside.
 * indptr: (r + 1,) int64, indptr[0] = 0, non-decreasing, indptr[r] = len(indices); indices: int64,
 * 0 <= indices < len(x); data: float64 like indices; x: (k,) float64; out: writable (r,) float64. */
static PyObject *unit_rows(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "unit_rows(indptr, indices, data, x, out)");
        return NULL;
    }
    Py_buffer bufs[5];
    int held = 0;
    PyObject *res = NULL;
    if ((held = acquire(args, bufs, 5, 0x3u, 0x10u, "unit_rows")) < 5)
        goto done;
    const Py_ssize_t r = bufs[4].len / 8, nnz = bufs[1].len / 8, k = bufs[3].len / 8;
    const long long *indptr = bufs[0].buf, *indices = bufs[1].buf;
    if (bufs[0].len != (r + 1) * 8 || bufs[2].len != nnz * 8 || indptr[0] != 0 || indptr[r] != nnz) {
        PyErr_SetString(PyExc_ValueError, "unit_rows: indptr (r + 1,) from 0 to len(indices), data like indices, out (r,)");
        goto done;
    }
    for (Py_ssize_t i = 0; i < r; i++)
        if (indptr[i + 1] < indptr[i]) {
            PyErr_SetString(PyExc_ValueError, "unit_rows: indptr must be non-decreasing");
            goto done;
        }
    for (Py_ssize_t j = 0; j < nnz; j++)
        if (indices[j] < 0 || indices[j] >= k) {
            PyErr_SetString(PyExc_ValueError, "unit_rows: indices out of range of x");
            goto done;
        }
    const double *data = bufs[2].buf, *x = bufs[3].buf;
    double *out = bufs[4].buf, low = INFINITY;
    int nan = 0;
    for (Py_ssize_t i = 0; i < r; i++) {
        double s = 0.0;
        for (long long j = indptr[i]; j < indptr[i + 1]; j++)
            s += data[j] * x[indices[j]];
        out[i] = s;
        nan |= s != s;
        const double in = s < 1.0 - s ? s : 1.0 - s;
        low = in < low ? in : low;
    }
    res = PyFloat_FromDouble(nan ? NAN : low);
done:
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* out[i, j] = S[i, 0] x[j] + S[i, 1] x[k + j] for S (r, 2), x (2k,), out (r, k): rule_nodes' and step_load's loop. */
ALWAYS_INLINE void node_states(const double *S, const double *x, double *out, Py_ssize_t r, Py_ssize_t k) {
    const double *xd = x + k;
    for (Py_ssize_t i = 0; i < r; i++) {
        const double a = S[2 * i], b = S[2 * i + 1];
        for (Py_ssize_t j = 0; j < k; j++)
            out[i * k + j] = a * x[j] + b * xd[j];
    }
}

/* rule_nodes(S, X, out): out[i, :] = S[i, 0] X[:k] + S[i, 1] X[k:] for S (r, 2), X = [x; x_d] (2k,),
 * out (r, k): a fixed rule's node states (1 - s_i) x + s_i x_d (and x_d - x for the row [-1, 1]). */
static PyObject *rule_nodes(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "rule_nodes(S, X, out)");
        return NULL;
    }
    Py_buffer bufs[3];
    int held = 0;
    PyObject *res = NULL;
    if ((held = acquire(args, bufs, 3, 0x0u, 0x4u, "rule_nodes")) < 3)
        goto done;
    const Py_ssize_t r = bufs[0].len / 16, k = bufs[1].len / 16;
    if (bufs[0].len != 2 * r * 8 || bufs[1].len != 2 * k * 8 || bufs[2].len != r * k * 8) {
        PyErr_SetString(PyExc_ValueError, "rule_nodes: S (r, 2), X (2k,), out (r, k)");
        goto done;
    }
    node_states(bufs[0].buf, bufs[1].buf, bufs[2].buf, r, k);
    res = Py_None;
    Py_INCREF(res);
done:
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* max_j |x[k + j] - x[j]| w[j] for j < k (x = [x; x_d], 2k values): a step's segment size; NaN if a
 * term is NaN. segment_size's and step_rows' one loop. */
ALWAYS_INLINE double scaled_gap(const double *x, const double *w, Py_ssize_t k) {
    double m = 0.0;
    int nan = 0;
    for (Py_ssize_t j = 0; j < k; j++) {
        const double d = fabs(x[k + j] - x[j]) * w[j];
        nan |= d != d;
        m = d > m ? d : m;
    }
    return nan ? NAN : m;
}

/* segment_size(X, inv_scale) -> max_j |X[k + j] - X[j]| * inv_scale[j]
 *
 * X: (2k,) float64 = [x; x_d], inv_scale: (k,) float64 (>= 0): the size of the segment from x to
 * x_d in the norm a controller step picks its node count by (NaN if some difference is NaN). */
static PyObject *segment_size(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "segment_size(X, inv_scale)");
        return NULL;
    }
    Py_buffer sb, xb;
    const double *w = doubles(args[1], &sb, -1, 0, "inv_scale");
    if (w == NULL)
        return NULL;
    const Py_ssize_t k = sb.len / (Py_ssize_t)sizeof(double);
    const double *x = doubles(args[0], &xb, 2 * k, 0, "X");
    if (x == NULL) {
        PyBuffer_Release(&sb);
        return NULL;
    }
    const double m = scaled_gap(x, w, k);
    PyBuffer_Release(&xb);
    PyBuffer_Release(&sb);
    return PyFloat_FromDouble(m);
}

/* A step's five input vectors in[0..5) into X (5n,) = [q, v, q_d, v_d, a_d] (step_rows' and step_load's
 * loading): 1 if copied and every value is finite, 0 if copied with a value not finite, -1 without an
 * exception and with X untouched if some vector is not a 1-d C-contiguous float64 buffer of n values. */
static int load_rows(PyObject *const *in, double *X, Py_ssize_t n) {
    Py_buffer b[5];
    int held = 0;
    for (; held < 5; held++) {
        if (PyObject_GetBuffer(in[held], &b[held], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            PyErr_Clear();
            break;
        }
        if (b[held].ndim != 1 || b[held].shape[0] != n || b[held].itemsize != 8 || b[held].format == NULL ||
            strcmp(b[held].format, "d") != 0) {
            PyBuffer_Release(&b[held]);
            break;
        }
    }
    int ok = held == 5;
    for (int k = 0; ok && k < 5; k++) {
        memmove(X + k * n, b[k].buf, (size_t)n * sizeof(double));
        for (Py_ssize_t j = 0; j < n; j++)
            ok &= isfinite(X[k * n + j]) != 0;
    }
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&b[h]);
    return held < 5 ? -1 : ok;
}

/* step_rows(X, q, v, q_d, v_d, a_d, inv_scale) -> segment size, NaN, or None
 *
 * A controller step's inputs into its work rows, with the size that picks its node count: copies the
 * five vectors into X (5n,) = [q, v, q_d, v_d, a_d] and returns max_j |x_d - x|_j inv_scale[j] for
 * x = [q, v], x_d = [q_d, v_d] (as segment_size on X[:4n]); inv_scale (2n,). NaN if a copied value is
 * not finite. None, without an exception and with X untouched, if some vector is not a 1-d C-contiguous
 * float64 buffer of n values (the caller's general path then converts it or says what is wrong). */
static PyObject *step_rows(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "step_rows(X, q, v, q_d, v_d, a_d, inv_scale)");
        return NULL;
    }
    Py_buffer xb, wb;
    double *X = (double *)doubles(args[0], &xb, -1, 1, "X");
    if (X == NULL)
        return NULL;
    const double *w = doubles(args[6], &wb, -1, 0, "inv_scale");
    if (w == NULL) {
        PyBuffer_Release(&xb);
        return NULL;
    }
    const Py_ssize_t n = wb.len / 16;
    PyObject *res = NULL;
    if (wb.len != 16 * n || xb.len != 40 * n) {
        PyErr_SetString(PyExc_ValueError, "step_rows: X (5n,) and inv_scale (2n,) float64");
        goto done;
    }
    const int loaded = load_rows(args + 1, X, n);
    if (loaded < 0) {
        res = Py_None;
        Py_INCREF(res);
    } else {
        res = PyFloat_FromDouble(loaded ? scaled_gap(X, w, 2 * n) : NAN);
    }
done:
    PyBuffer_Release(&wb);
    PyBuffer_Release(&xb);
    return res;
}

/* out = (C0 + sum_k r_k C_k) e for C0 (n, c) and C_k's nnz nonzeros (idx[t] = (k - 1, i, j), val[t]), as
 * affine_apply and step_finish compute it. */
ALWAYS_INLINE void affine_gain(const double *C0, const double *r, const double *e, const long long *idx,
                               const double *val, Py_ssize_t nnz, double *out, Py_ssize_t n, Py_ssize_t c) {
    for (Py_ssize_t i = 0; i < n; i++) {
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < c; j++)
            acc += C0[i * c + j] * e[j];
        out[i] = acc;
    }
    for (Py_ssize_t t = 0; t < nnz; t++)
        out[idx[3 * t + 1]] += val[t] * r[idx[3 * t]] * e[idx[3 * t + 2]];
}

/* 1 if idx (nnz, 3) indexes C_k[i, j] with 0 <= k < p, 0 <= i < n, 0 <= j < c. */
static int gain_indices(const long long *idx, Py_ssize_t nnz, Py_ssize_t p, Py_ssize_t n, Py_ssize_t c) {
    for (Py_ssize_t t = 0; t < nnz; t++)
        if (idx[3 * t] < 0 || idx[3 * t] >= p || idx[3 * t + 1] < 0 || idx[3 * t + 1] >= n || idx[3 * t + 2] < 0 ||
            idx[3 * t + 2] >= c)
            return 0;
    return 1;
}

/* affine_apply(C0, r, e, idx, val, out): out = (C0 + sum_k r_k C_k) e, the affine gain F(r) applied to e
 * without forming F, with C_1..C_p given by their nonzeros: C_k[i, j] = val[t] for idx[t] = (k - 1, i, j)
 * (the controller step's u = F(θ) ē for affine gains, whose C_k have a few nonzeros each).
 * C0: (n, c) float64; r: (>= p,) (a longer buffer's first p values are read); e: (c,); idx: (nnz, 3)
 * int64, 0 <= k < len(r), 0 <= i < n, 0 <= j < c;
 * val: (nnz,) float64; out: writable (n,) float64; C order. */
static PyObject *affine_apply(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "affine_apply(C0, r, e, idx, val, out)");
        return NULL;
    }
    Py_buffer bufs[6];
    int held = 0;
    PyObject *res = NULL;
    if ((held = acquire(args, bufs, 6, 0x8u, 0x20u, "affine_apply")) < 6)
        goto done;
    const Py_ssize_t p = bufs[1].len / 8, c = bufs[2].len / 8, n = bufs[5].len / 8, nnz = bufs[4].len / 8;
    if (bufs[0].len != n * c * 8 || bufs[3].len != 3 * nnz * 8) {
        PyErr_SetString(PyExc_ValueError, "affine_apply: C0 (n, c) for out (n,), e (c,); idx (nnz, 3) for val (nnz,)");
        goto done;
    }
    if (!gain_indices(bufs[3].buf, nnz, p, n, c)) {
        PyErr_SetString(PyExc_ValueError, "affine_apply: idx out of range");
        goto done;
    }
    affine_gain(bufs[0].buf, bufs[1].buf, bufs[2].buf, bufs[3].buf, bufs[4].buf, nnz, bufs[5].buf, n, c);
    res = Py_None;
    Py_INCREF(res);
done:
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* The correction of exact_step (ctpdc.control.pdc's docstring has the maths).
 * r = R[:p], e = ē (2n,); the model's rows ŷ(r) = C0 e + J r with J's nonzeros J[prow[u], k] = a_u =
 * sum_{t in [tptr[u], tptr[u+1])} val[t] e[cols[t]] for the pairs u in [kptr[k], kptr[k+1]) of
 * parameter k (one pair per (k, row)); the target y = -(Nd - N + d * e[n:]), times M^-1 when L (the
 * Cholesky factor of M as cholesky() writes it) is given. r += J^T λ with (J J^T) λ = y - ŷ(r), by
 * Cholesky; a pivot at most 1e-13 of its diagonal (or a zero diagonal) drops its equation (λ_i = 0).
 * The corrected r goes to raw (p,) and R[:p] = r clipped into [0, 1]. Returns how far raw and
 * R[p:rl] lie inside (0, 1) (NaN if a value is NaN). work: U + n n + 3 n doubles, K2: n n.
 * The pairs by row (rptr (n + 1), rpair (U): row i's pairs in ascending k; pk (U): a pair's parameter) let
 * the sums over k run row by row, each in ascending k as by parameter: the same sums, the same rounding. */
typedef struct {
    Py_ssize_t p, U, nnz;
    const long long *kptr, *prow, *tptr, *cols, *rptr, *rpair, *pk;
    const double *val, *C0, *d;
} Correction;

/* The doubles' worth of space correction_layout needs for the pairs by row, from I's head (0 if it cannot say). */
static Py_ssize_t correction_extra(const long long *I, Py_ssize_t il, Py_ssize_t n) {
    return il >= 3 && I[1] >= 0 && I[1] <= il && n >= 1 && n <= il ? n + 1 + 2 * (Py_ssize_t)I[1] : 0;
}

/* c from I, F (exact_plan's layout; order: correction_extra's space for the pairs by row); 1 if consistent. */
static int correction_layout(Correction *c, const long long *I, Py_ssize_t il, const double *F, Py_ssize_t fl,
                             Py_ssize_t n, long long *order, Py_ssize_t *used_i, Py_ssize_t *used_f) {
    if (il < 3)
        return 0;
    c->p = (Py_ssize_t)I[0], c->U = (Py_ssize_t)I[1], c->nnz = (Py_ssize_t)I[2];
    const Py_ssize_t p = c->p, U = c->U, nnz = c->nnz;
    if (p < 0 || U < 0 || nnz < 0 || il < 3 + (p + 1) + U + (U + 1) + nnz || fl < nnz + 2 * n * n + n)
        return 0;
    c->kptr = I + 3, c->prow = c->kptr + p + 1, c->tptr = c->prow + U, c->cols = c->tptr + U + 1;
    c->val = F, c->C0 = F + nnz, c->d = c->C0 + 2 * n * n;
    int bad = c->kptr[0] != 0 || c->kptr[p] != U || c->tptr[0] != 0 || c->tptr[U] != nnz;
    for (Py_ssize_t k = 0; k < p; k++)
        bad |= c->kptr[k + 1] < c->kptr[k];
    for (Py_ssize_t u = 0; u < U; u++)
        bad |= c->tptr[u + 1] < c->tptr[u] || c->prow[u] < 0 || c->prow[u] >= n;
    for (Py_ssize_t k = 0; !bad && k < p; k++) /* one pair per (k, row): rows ascending within k */
        for (long long u = c->kptr[k] + 1; u < c->kptr[k + 1]; u++)
            bad |= c->prow[u] <= c->prow[u - 1];
    for (Py_ssize_t t = 0; t < nnz; t++)
        bad |= c->cols[t] < 0 || c->cols[t] >= 2 * n;
    if (bad || order == NULL || correction_extra(I, il, n) != n + 1 + 2 * U)
        return 0;
    long long *rptr = order, *rpair = rptr + n + 1, *pk = rpair + U;
    memset(rptr, 0, (size_t)(n + 1) * sizeof(long long));
    for (Py_ssize_t k = 0; k < p; k++)
        for (long long u = c->kptr[k]; u < c->kptr[k + 1]; u++) {
            pk[u] = k;
            rptr[c->prow[u] + 1]++;
        }
    for (Py_ssize_t i = 0; i < n; i++)
        rptr[i + 1] += rptr[i];
    for (Py_ssize_t i = 0; i < n; i++) /* rptr[i] is row i's next slot while filling, its start afterwards */
        for (Py_ssize_t u = 0; u < U; u++)
            if (c->prow[u] == i)
                rpair[rptr[i]++] = u;
    for (Py_ssize_t i = n; i > 0; i--)
        rptr[i] = rptr[i - 1];
    rptr[0] = 0;
    c->rptr = rptr, c->rpair = rpair, c->pk = pk;
    *used_i = 3 + (p + 1) + U + (U + 1) + nnz;
    *used_f = nnz + 2 * n * n + n;
    return 1;
}

static double correct(const Correction *c, double *R, double *raw, Py_ssize_t rl, const double *e, const double *Nd,
                      const double *N, const double *Lm, Py_ssize_t n, double *work) {
    const Py_ssize_t p = c->p;
    const long long *kptr = c->kptr, *prow = c->prow, *tptr = c->tptr, *cols = c->cols, *rptr = c->rptr,
                    *rpair = c->rpair, *pk = c->pk;
    const double *val = c->val, *C0 = c->C0, *d = c->d;
    double *a = work, *K = a + c->U, *y = K + n * n, *z = y + n, *lam = z + n, *L = K; /* L overwrites K */
    for (Py_ssize_t i = 0; i < n; i++)
        y[i] = -(Nd[i] - N[i] + d[i] * e[n + i]);
    if (Lm)
        cholesky_solve(Lm, y, n, 1);
    for (Py_ssize_t i = 0; i < n; i++) { /* the residual y - C0 e - J r, and K = J J^T */
        double s = y[i];
        for (Py_ssize_t j = 0; j < 2 * n; j++)
            s -= C0[i * 2 * n + j] * e[j];
        y[i] = s;
    }
    for (Py_ssize_t u = 0; u < c->U; u++) { /* J's nonzeros */
        double s = 0.0;
        for (long long t = tptr[u]; t < tptr[u + 1]; t++)
            s += val[t] * e[cols[t]];
        a[u] = s;
    }
    memset(K, 0, (size_t)(n * n) * sizeof(double));
    for (Py_ssize_t i = 0; i < n; i++) { /* y -= J r and K = J J^T (one triangle; mirrored below), row by row */
        double yi = y[i], kii = 0.0;  /* K[i, i] only from the pair itself: rows are distinct within k */
        for (long long v = rptr[i]; v < rptr[i + 1]; v++) {
            const long long u = rpair[v], k = pk[u];
            const double s = a[u];
            yi -= s * R[k];
            for (long long w = kptr[k]; w < u; w++)
                K[i * n + prow[w]] += s * a[w];
            kii += s * s;
        }
        y[i] = yi;
        K[i * n + i] = kii;
    }
    int nan = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        nan |= y[i] != y[i];
        for (Py_ssize_t j = 0; j < i; j++) {
            const double s = K[i * n + j] + K[j * n + i];
            K[i * n + j] = K[j * n + i] = s;
        }
    }
    if (nan)
        return NAN;
    /* Cholesky in place (lower triangle: L; K's upper triangle keeps the input) that drops a
     * (numerically) dependent equation; the diagonal's input is read before it is overwritten */
    for (Py_ssize_t j = 0; j < n; j++) {
        double s = K[j * n + j];
        const double diag = s;
        for (Py_ssize_t k = 0; k < j; k++)
            s -= L[j * n + k] * L[j * n + k];
        const double r = s > 1e-13 * diag ? 1.0 / sqrt(s) : 0.0;
        L[j * n + j] = r;
        for (Py_ssize_t i = j + 1; i < n; i++) {
            double t = K[j * n + i]; /* = K[i, j], from the untouched upper triangle */
            for (Py_ssize_t k = 0; k < j; k++)
                t -= L[i * n + k] * L[j * n + k];
            L[i * n + j] = t * r;
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) { /* L z = ρ, L^T λ = z (a dropped row: r = 0, so z_i = λ_i = 0) */
        double s = y[i];
        for (Py_ssize_t k = 0; k < i; k++)
            s -= L[i * n + k] * z[k];
        z[i] = s * L[i * n + i];
    }
    for (Py_ssize_t i = n - 1; i >= 0; i--) {
        double s = z[i];
        for (Py_ssize_t k = i + 1; k < n; k++)
            s -= L[k * n + i] * lam[k];
        lam[i] = s * L[i * n + i];
    }
    double low = INFINITY;
    for (Py_ssize_t k = 0; k < p; k++) {
        double s = R[k];
        for (long long u = kptr[k]; u < kptr[k + 1]; u++)
            s += a[u] * lam[prow[u]];
        raw[k] = s;
        nan |= s != s;
        const double in = s < 1.0 - s ? s : 1.0 - s;
        low = in < low ? in : low;
        R[k] = s < 0.0 ? 0.0 : (s > 1.0 ? 1.0 : s);
    }
    for (Py_ssize_t i = p; i < rl; i++) {
        const double v = R[i], in = v < 1.0 - v ? v : 1.0 - v;
        nan |= v != v;
        low = in < low ? in : low;
    }
    return nan ? NAN : low;
}

/* exact_plan(I, F, n) -> plan: exact_step's layout, validated once and copied (a capsule)
 *
 * I: int64 [p, U, nnz, kptr (p + 1), prow (U), tptr (U + 1), cols (nnz), x0, rows, indptr (rows + 1),
 * indices (nnzS)]; F: float64 [val (nnz), C0 (n, 2n) row-major, d (n), S's values (nnzS)]: the
 * correction (function correct) and the schedule's product S in compressed rows, reading x = buf[x0:]
 * (as unit_rows); n joints. A ValueError if the layout is inconsistent. */
typedef struct {
    Correction c;
    Py_ssize_t n, x0, rows, reach; /* reach: 1 + the largest index of x that S reads (0: none) */
    const long long *indptr, *indices;
    const double *Sv;
} ExactPlan;

static const char PLAN[] = "ctpdc._kernels.exact_plan";

static void plan_free(PyObject *capsule) { PyMem_Free(PyCapsule_GetPointer(capsule, PLAN)); }

static PyObject *exact_plan(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "exact_plan(I, F, n)");
        return NULL;
    }
    const Py_ssize_t n = PyLong_AsSsize_t(args[2]);
    if (n == -1 && PyErr_Occurred())
        return NULL;
    Py_buffer bufs[2];
    int held = 0;
    PyObject *res = NULL;
    ExactPlan *plan = NULL;
    if ((held = acquire(args, bufs, 2, 0x1u, 0x0u, "exact_plan")) < 2)
        goto done;
    const Py_ssize_t il = bufs[0].len / 8, fl = bufs[1].len / 8, extra = correction_extra(bufs[0].buf, il, n);
    /* the struct, then the copies of I, F, then the pairs by row */
    plan = PyMem_Malloc(sizeof(ExactPlan) + (size_t)(il + fl + extra) * 8);
    if (plan == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    long long *I = (long long *)(plan + 1);
    double *F = (double *)(I + il);
    memcpy(I, bufs[0].buf, (size_t)il * 8);
    memcpy(F, bufs[1].buf, (size_t)fl * 8);
    Py_ssize_t ui = 0, uf = 0;
    int ok = n >= 1 && correction_layout(&plan->c, I, il, F, fl, n, extra ? (long long *)(F + fl) : NULL, &ui, &uf) &&
             il >= ui + 2;
    const Py_ssize_t x0 = ok ? (Py_ssize_t)I[ui] : -1, rows = ok ? (Py_ssize_t)I[ui + 1] : -1;
    ok = ok && x0 >= 0 && rows >= plan->c.p && il >= ui + 2 + rows + 1;
    const long long *indptr = ok ? I + ui + 2 : NULL, *indices = ok ? indptr + rows + 1 : NULL;
    const Py_ssize_t nnzS = ok ? (Py_ssize_t)indptr[rows] : -1;
    ok = ok && indptr[0] == 0 && nnzS >= 0 && il == ui + 2 + rows + 1 + nnzS && fl == uf + nnzS;
    for (Py_ssize_t i = 0; ok && i < rows; i++)
        ok = indptr[i + 1] >= indptr[i];
    Py_ssize_t reach = 0;
    for (Py_ssize_t j = 0; ok && j < nnzS; j++) {
        ok = indices[j] >= 0;
        reach = indices[j] + 1 > reach ? (Py_ssize_t)indices[j] + 1 : reach;
    }
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "exact_plan: I and F as documented for n >= 1 joints");
        goto done;
    }
    plan->n = n, plan->x0 = x0, plan->rows = rows, plan->reach = reach;
    plan->indptr = indptr, plan->indices = indices, plan->Sv = F + uf;
    res = PyCapsule_New(plan, PLAN, plan_free);
    if (res != NULL)
        plan = NULL; /* the capsule owns it */
done:
    PyMem_Free(plan);
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* 1 if buffers of these lengths [doubles] fit the plan: the work vector (bl), R (rl), raw (pl), e (el),
 * Nd, N (ndl, nl), M (mlen: n n, or 0 for the torque law). */
static int exact_fits(const ExactPlan *plan, Py_ssize_t bl, Py_ssize_t rl, Py_ssize_t pl, Py_ssize_t el,
                      Py_ssize_t ndl, Py_ssize_t nl, Py_ssize_t mlen) {
    const Py_ssize_t n = plan->n, x0 = plan->x0;
    return x0 <= bl && plan->reach <= bl - x0 && rl == plan->rows && pl == plan->c.p && el == 2 * n && ndl == n &&
           nl == n && (mlen == 0 || (mlen == n * n && x0 >= 2 * n * n && bl >= x0 + 2 * n * n));
}

/* The work space exact_core needs [doubles]. */
static size_t exact_work(const ExactPlan *plan) { return (size_t)(plan->c.U + 2 * plan->n * plan->n + 3 * plan->n + 1); }

/* exact_step's arithmetic on checked buffers (B the work vector, R (rows,), raw (p,), e (2n,), Nd, N (n,),
 * M (n, n) or NULL for the torque law; work: exact_work(plan) doubles): returns low, or NaN. */
static double exact_core(const ExactPlan *plan, double *B, double *R, double *raw, const double *e, const double *Nd,
                         const double *N, const double *M, double *work) {
    const Correction *c = &plan->c;
    const Py_ssize_t n = plan->n, x0 = plan->x0, rows = plan->rows;
    double *Lm = work + c->U + n * n + 3 * n;
    if (M) { /* G = M^-1 (K - [N1 N2]), K = [0 | -D]: rows of L y = k, then L^T G = y */
        if (!cholesky(M, Lm, n))
            return NAN;
        double *G = B + x0;
        const double *N1 = B, *N2 = B + n * n;
        for (Py_ssize_t i = 0; i < n; i++)
            for (Py_ssize_t j = 0; j < n; j++) {
                G[i * 2 * n + j] = -N1[i * n + j];
                G[i * 2 * n + n + j] = -N2[i * n + j] - (i == j ? c->d[i] : 0.0);
            }
        cholesky_solve(Lm, G, n, 2 * n);
    }
    const double *x = B + x0, *Sv = plan->Sv;
    const long long *indptr = plan->indptr, *indices = plan->indices;
    for (Py_ssize_t i = 0; i < rows; i++) { /* R = S x */
        double s = 0.0;
        for (long long j = indptr[i]; j < indptr[i + 1]; j++)
            s += Sv[j] * x[indices[j]];
        R[i] = s;
    }
    return correct(c, R, raw, rows, e, Nd, N, M ? Lm : NULL, n, work);
}

/* exact_step(buf, R, raw, plan, e, Nd, N, M) -> how far θ and the state lie inside their boxes
 *
 * A controller step after its Pinocchio calls, in one call, on the layout of ``plan`` (exact_plan):
 * with M (n, n) given (feeds 'MinvN'), G = -M^-1 [N1, N2 + D] (n, 2n) row-major into
 * buf[x0 : x0 + 2 n n] from NN = buf[:2 n n] = (vec N1, vec N2) row-major; then R = S x (x = buf[x0:]),
 * then the correction (function correct): raw = the corrected r, R[:p] = raw clipped. len(R) = rows;
 * e (2n,), Nd, N (n,); M (n, n) symmetric positive definite, or empty for the torque law (no solve;
 * y not multiplied by M^-1). Returns min(raw, 1 - raw, R[p:], 1 - R[p:]).
 * NaN (raw unchanged; buf's G and R may be written) if M is not definite or a value is NaN. */
static PyObject *exact_step(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "exact_step(buf, R, raw, plan, e, Nd, N, M)");
        return NULL;
    }
    const ExactPlan *plan = PyCapsule_IsValid(args[3], PLAN) ? PyCapsule_GetPointer(args[3], PLAN) : NULL;
    if (plan == NULL) {
        PyErr_SetString(PyExc_TypeError, "exact_step: plan must be exact_plan's");
        return NULL;
    }
    PyObject *const arrays[7] = {args[0], args[1], args[2], args[4], args[5], args[6], args[7]};
    Py_buffer bufs[7];
    int held = 0;
    PyObject *res = NULL;
    double *work = NULL;
    if ((held = acquire(arrays, bufs, 7, 0x0u, 0x7u, "exact_step")) < 7)
        goto done;
    const Py_ssize_t mlen = bufs[6].len / 8;
    if (!exact_fits(plan, bufs[0].len / 8, bufs[1].len / 8, bufs[2].len / 8, bufs[3].len / 8, bufs[4].len / 8,
                    bufs[5].len / 8, mlen)) {
        PyErr_SetString(PyExc_ValueError, "exact_step: buf, R (rows,), raw (p,) for the plan, e (2n,), "
                                          "Nd, N (n,), M (n, n) or empty");
        goto done;
    }
    double stack[1024];
    work = exact_work(plan) <= 1024 ? stack : PyMem_Malloc(exact_work(plan) * sizeof(double)); /* the heap only for large models */
    if (work == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    res = PyFloat_FromDouble(exact_core(plan, bufs[0].buf, bufs[1].buf, bufs[2].buf, bufs[3].buf, bufs[4].buf,
                                        bufs[5].buf, mlen ? bufs[6].buf : NULL, work));
done:
    if (work != stack)
        PyMem_Free(work);
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* out = M (a_d - u) + Nd + d v_d (law 1) or M a_d - u + Nd + d v_d (law 0), X = [q, v, q_d, v_d, a_d]:
 * inner_torque's and step_finish's law. */
ALWAYS_INLINE void law_torque(const double *M, const double *X, const double *u, const double *Nd, const double *d,
                              double *out, Py_ssize_t n, long law) {
    const double *vd = X + 3 * n, *ad = X + 4 * n;
    for (Py_ssize_t i = 0; i < n; i++) {
        double s = 0.0;
        for (Py_ssize_t j = 0; j < n; j++)
            s += M[i * n + j] * (law ? ad[j] - u[j] : ad[j]);
        out[i] = s + Nd[i] + d[i] * vd[i] - (law ? 0.0 : u[i]);
    }
}

/* inner_torque(M, X, u, Nd, d, out, law): a controller step's inner law with the drives' damping,
 * law 1 (acceleration): out = M (a_d - u) + Nd + d * v_d; law 0 (torque): out = M a_d - u + Nd + d * v_d
 * (ctpdc.control.law). M (n, n), X = [q, v, q_d, v_d, a_d] (5n,), u, Nd, d, out (n,): float64, C order. */
static PyObject *inner_torque(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "inner_torque(M, X, u, Nd, d, out, law)");
        return NULL;
    }
    const long law = PyLong_AsLong(args[6]);
    if (law == -1 && PyErr_Occurred())
        return NULL;
    Py_buffer bufs[6];
    int held = 0;
    PyObject *res = NULL;
    if ((held = acquire(args, bufs, 6, 0x0u, 0x20u, "inner_torque")) < 6)
        goto done;
    const Py_ssize_t n = bufs[5].len / 8;
    if (bufs[0].len != n * n * 8 || bufs[1].len != 5 * n * 8 || bufs[2].len != n * 8 || bufs[3].len != n * 8 ||
        bufs[4].len != n * 8 || (law != 0 && law != 1)) {
        PyErr_SetString(PyExc_ValueError, "inner_torque: M (n, n), X (5n,), u, Nd, d, out (n,), law 0 or 1");
        goto done;
    }
    law_torque(bufs[0].buf, bufs[1].buf, bufs[2].buf, bufs[3].buf, bufs[4].buf, bufs[5].buf, n, law);
    res = Py_None;
    Py_INCREF(res);
done:
    for (int h = 0; h < held; h++)
        PyBuffer_Release(&bufs[h]);
    return res;
}

/* ---------------------------------------------------------------- a controller step on one plan
 * step_plan(exact, arrays, ladder, xoff, law, minv, floor, keep) -> plan (a capsule)
 *
 * The buffers of a PDC step (ctpdc.control.pdc), acquired once here and held until the capsule is freed:
 * acquiring each argument's buffer on every call was most of the step's cost beside Pinocchio's. Then a
 * step is step_load (the inputs, the segment size, the rung, its node states), the rung's Pinocchio calls
 * (the caller's), and step_finish (everything else), with no buffer acquisition.
 *
 *  exact  : exact_plan's capsule (the correction and the schedule's product S), held;
 *  arrays : (buf, R, raw, M, Nd, N, u, tau, inv_scale, damping, C0, idx, val), float64 (idx int64), C order:
 *      buf  writable, the work vector of exact_step: NN = buf[:2 n n] (the rule's sums, written here), G, and
 *           the rows X = buf[xoff : xoff + 5n] = [q, v, q_d, v_d, a_d];
 *      R (rows,), raw (p,): writable, exact_step's;
 *      M (n n): the memory where Pinocchio's crba leaves M(q) (symmetric: either storage order);
 *      Nd, N (n,): where nonLinearEffects leaves N(q_d, v_d) and N(q, v) (two Data objects);
 *      u, tau (n,): writable, the outer-loop signal u = F(θ) ē and the torque;
 *      inv_scale (2n,): the segment size's weights (step_rows'); damping (n,): the law's D;
 *      C0 (n, 2n), idx (nnz, 3), val (nnz,): the affine gain on its nonzeros (affine_apply's);
 *  ladder : tuple of rungs (size, S, QV, W, records); a segment of size h takes the first rung with h <= size
 *      (the last if none): S (m + 1, 2) the coefficients of the node states (rule_nodes'), QV (m + 1, 2n)
 *      writable the node states the rung's derivative calls read (row m: ē = x_d - x), W (m,) the weights,
 *      records: 2m buffers of n n, node k's dtau_dq and dtau_dv (records[2k], records[2k + 1]; rule_sums');
 *  xoff : where X starts in buf; law : inner_torque's code (0 torque, 1 acceleration); minv : 1 if θ reads
 *      M^-1 N (M enters the solve and the correction, exact_step's M), 0 for the torque law's θ (N);
 *  floor : segments of size <= floor are left to the caller's general path (not corrected);
 *  keep : any object, kept alive with the plan (the owners of memory that the views do not keep alive:
 *      Pinocchio's Data objects behind M, Nd, N and the records).
 * A ValueError if a length does not fit the exact plan's n, p and rows. */
typedef struct {
    double size;
    Py_ssize_t m;
    const double *S, *W, **records;
    double *QV;
} Rung;

enum { A_BUF, A_R, A_RAW, A_M, A_ND, A_N, A_U, A_TAU, A_SCALE, A_DAMP, A_C0, A_IDX, A_VAL, ARRAYS };

typedef struct {
    PyObject *exact, *keep;
    const ExactPlan *ep;
    Py_ssize_t n, xoff, nnz, rungs, held;
    long law;
    int minv;
    double floor;
    void *a[ARRAYS];   /* the arrays' memory, in the order above */
    Py_buffer *views;  /* held: the arrays', then each rung's S, QV, W and records */
    Rung *rung;
    double *work;      /* exact_core's */
} StepPlan;

static const char STEP_PLAN[] = "ctpdc._kernels.step_plan";

static void step_plan_clear(StepPlan *P) {
    if (P == NULL)
        return;
    for (Py_ssize_t h = 0; h < P->held; h++)
        PyBuffer_Release(&P->views[h]);
    for (Py_ssize_t k = 0; P->rung && k < P->rungs; k++)
        PyMem_Free(P->rung[k].records);
    PyMem_Free(P->rung);
    PyMem_Free(P->views);
    PyMem_Free(P->work);
    Py_XDECREF(P->exact);
    Py_XDECREF(P->keep);
    PyMem_Free(P);
}

static void step_plan_free(PyObject *capsule) { step_plan_clear(PyCapsule_GetPointer(capsule, STEP_PLAN)); }

/* The next held view: obj's buffer, C-contiguous float64 of len doubles (any if len < 0); NULL with an exception. */
static double *step_view(StepPlan *P, PyObject *obj, Py_ssize_t len, int writable) {
    Py_buffer *v = &P->views[P->held];
    const double *x = doubles(obj, v, len, writable, "step_plan's arrays");
    if (x != NULL)
        P->held++;
    return (double *)x;
}

static PyObject *step_plan(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8 || !PyTuple_Check(args[1]) || PyTuple_GET_SIZE(args[1]) != ARRAYS || !PyTuple_Check(args[2]) ||
        PyTuple_GET_SIZE(args[2]) < 1) {
        PyErr_SetString(PyExc_TypeError, "step_plan(exact, arrays: 13-tuple, ladder: non-empty tuple, xoff, law, "
                                         "minv, floor, keep)");
        return NULL;
    }
    const ExactPlan *ep = PyCapsule_IsValid(args[0], PLAN) ? PyCapsule_GetPointer(args[0], PLAN) : NULL;
    if (ep == NULL) {
        PyErr_SetString(PyExc_TypeError, "step_plan: exact must be exact_plan's");
        return NULL;
    }
    const Py_ssize_t xoff = PyLong_AsSsize_t(args[3]);
    const long law = PyLong_AsLong(args[4]), minv = PyLong_AsLong(args[5]);
    const double floor = PyFloat_AsDouble(args[6]);
    if (PyErr_Occurred())
        return NULL;
    PyObject *ladder = args[2];
    const Py_ssize_t rungs = PyTuple_GET_SIZE(ladder), n = ep->n, nn = n * n;
    Py_ssize_t count = ARRAYS;
    for (Py_ssize_t k = 0; k < rungs; k++) {
        PyObject *r = PyTuple_GET_ITEM(ladder, k);
        if (!PyTuple_Check(r) || PyTuple_GET_SIZE(r) != 5 || !PyTuple_Check(PyTuple_GET_ITEM(r, 4))) {
            PyErr_SetString(PyExc_TypeError, "step_plan: a rung is (size, S, QV, W, records: tuple)");
            return NULL;
        }
        count += 3 + PyTuple_GET_SIZE(PyTuple_GET_ITEM(r, 4));
    }
    StepPlan *P = PyMem_Calloc(1, sizeof(StepPlan));
    if (P == NULL || (P->views = PyMem_Calloc((size_t)count, sizeof(Py_buffer))) == NULL ||
        (P->rung = PyMem_Calloc((size_t)rungs, sizeof(Rung))) == NULL ||
        (P->work = PyMem_Malloc(exact_work(ep) * sizeof(double))) == NULL) {
        step_plan_clear(P);
        return PyErr_NoMemory();
    }
    P->exact = Py_NewRef(args[0]), P->keep = Py_NewRef(args[7]), P->ep = ep;
    P->n = n, P->xoff = xoff, P->law = law, P->minv = minv != 0, P->floor = floor, P->rungs = rungs;
    const Py_ssize_t lens[ARRAYS] = {-1, ep->rows, ep->c.p, nn, n, n, n, n, 2 * n, n, 2 * nn, -1, -1};
    const unsigned writable = 1u << A_BUF | 1u << A_R | 1u << A_RAW | 1u << A_U | 1u << A_TAU;
    for (int j = 0; j < ARRAYS; j++) {
        if (j == A_IDX)
            continue;  /* int64: below */
        if ((P->a[j] = step_view(P, PyTuple_GET_ITEM(args[1], j), lens[j], (writable >> j) & 1)) == NULL)
            goto fail;
    }
    PyObject *idx = PyTuple_GET_ITEM(args[1], A_IDX);
    P->held += acquire(&idx, &P->views[P->held], 1, 0x1u, 0x0u, "step_plan"); /* held even if not int64 */
    if (PyErr_Occurred())
        goto fail;
    P->a[A_IDX] = P->views[P->held - 1].buf;
    const Py_ssize_t bl = P->views[A_BUF].len / 8;
    P->nnz = P->views[P->held - 2].len / 8; /* val's, acquired before idx */
    if (!exact_fits(ep, bl, ep->rows, ep->c.p, 2 * n, n, n, P->minv ? nn : 0) || xoff < 0 || xoff + 5 * n > bl ||
        bl < 2 * nn || P->views[P->held - 1].len != 3 * P->nnz * 8 ||
        !gain_indices(P->a[A_IDX], P->nnz, ep->c.p, n, 2 * n) || (law != 0 && law != 1)) {
        PyErr_SetString(PyExc_ValueError, "step_plan: the arrays as documented for the exact plan's n, p and rows, "
                                          "X inside buf, law 0 or 1");
        goto fail;
    }
    for (Py_ssize_t k = 0; k < rungs; k++) {
        PyObject *r = PyTuple_GET_ITEM(ladder, k), *records = PyTuple_GET_ITEM(r, 4);
        Rung *g = &P->rung[k];
        g->size = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 0));
        if (PyErr_Occurred() || (g->W = step_view(P, PyTuple_GET_ITEM(r, 3), -1, 0)) == NULL)
            goto fail;
        const Py_ssize_t m = g->m = P->views[P->held - 1].len / 8;
        if (m < 1 || PyTuple_GET_SIZE(records) != 2 * m) {
            PyErr_SetString(PyExc_ValueError, "step_plan: a rung has m >= 1 weights and 2m records");
            goto fail;
        }
        if ((g->S = step_view(P, PyTuple_GET_ITEM(r, 1), 2 * (m + 1), 0)) == NULL ||
            (g->QV = step_view(P, PyTuple_GET_ITEM(r, 2), (m + 1) * 2 * n, 1)) == NULL ||
            (g->records = PyMem_Malloc((size_t)(2 * m) * sizeof(double *))) == NULL)
            goto fail;
        for (Py_ssize_t t = 0; t < 2 * m; t++)
            if ((g->records[t] = step_view(P, PyTuple_GET_ITEM(records, t), nn, 0)) == NULL)
                goto fail;
    }
    PyObject *res = PyCapsule_New(P, STEP_PLAN, step_plan_free);
    if (res != NULL)
        return res;
fail:
    if (!PyErr_Occurred())
        PyErr_NoMemory();
    step_plan_clear(P);
    return NULL;
}

/* The plan of a step phase's call (args[0]) with ``want`` arguments, or NULL with a TypeError naming ``usage``. */
static const StepPlan *step_args(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, const char *usage) {
    const StepPlan *P = nargs == want && PyCapsule_IsValid(args[0], STEP_PLAN) ? PyCapsule_GetPointer(args[0], STEP_PLAN)
                                                                              : NULL;
    if (P == NULL)
        PyErr_Format(PyExc_TypeError, "%s: plan must be step_plan's", usage);
    return P;
}

/* step_load(plan, q, v, q_d, v_d, a_d) -> rung k >= 0, or -1
 *
 * A step's first phase: the inputs into X (as step_rows), the segment size h (step_rows'), the rung for h
 * and its node states QV = S [x; x_d] (rule_nodes'). -1 (no exception) where the caller's general path
 * must take the step: an input not a C-contiguous float64 (n,) vector (X untouched), a value not finite,
 * or h <= floor. */
static PyObject *step_load(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    const StepPlan *P = step_args(args, nargs, 6, "step_load(plan, q, v, q_d, v_d, a_d)");
    if (P == NULL)
        return NULL;
    const Py_ssize_t n = P->n;
    double *X = (double *)P->a[A_BUF] + P->xoff;
    if (load_rows(args + 1, X, n) < 1)
        return PyLong_FromLong(-1);
    const double h = scaled_gap(X, P->a[A_SCALE], 2 * n);
    if (!(h > P->floor))
        return PyLong_FromLong(-1);
    Py_ssize_t k = 0;
    while (k < P->rungs - 1 && !(h <= P->rung[k].size))
        k++;
    node_states(P->rung[k].S, X, P->rung[k].QV, P->rung[k].m + 1, 2 * n);
    return PyLong_FromSsize_t(k);
}

/* step_finish(plan, k) -> low
 *
 * A step's last phase, after rung k's derivative calls, crba and the two nonLinearEffects: the rule's sums
 * NN = sum_k w_k [dtau_dq_k, dtau_dv_k] (rule_sums'), exact_step (G, R = S x, θ corrected, R[:p] clipped;
 * M^-1 with minv), u = F(θ) ē (affine_apply's) and tau by the law (inner_torque's). Returns exact_step's low
 * (< 0: outside the box or the domain); NaN if exact_step declines (M not definite, a NaN: u and tau not
 * written; NN is). */
static PyObject *step_finish(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs) {
    const StepPlan *P = step_args(args, nargs, 2, "step_finish(plan, k)");
    if (P == NULL)
        return NULL;
    const Py_ssize_t k = PyLong_AsSsize_t(args[1]);
    if (k == -1 && PyErr_Occurred())
        return NULL;
    if (k < 0 || k >= P->rungs) {
        PyErr_SetString(PyExc_ValueError, "step_finish: k must be a rung of the plan");
        return NULL;
    }
    const Rung *g = &P->rung[k];
    const Py_ssize_t n = P->n, nn = n * n;
    double *B = P->a[A_BUF];
    memset(B, 0, (size_t)(2 * nn) * sizeof(double));
    for (Py_ssize_t t = 0; t < 2 * g->m; t++)
        add_scaled(B + (t % 2) * nn, g->W[t / 2], g->records[t], nn);
    const double *e = g->QV + g->m * 2 * n, *M = P->a[A_M], *Nd = P->a[A_ND];
    const double low = exact_core(P->ep, B, P->a[A_R], P->a[A_RAW], e, Nd, P->a[A_N], P->minv ? M : NULL, P->work);
    if (low == low) {
        affine_gain(P->a[A_C0], P->a[A_R], e, P->a[A_IDX], P->a[A_VAL], P->nnz, P->a[A_U], n, 2 * n);
        law_torque(M, B + P->xoff, P->a[A_U], Nd, P->a[A_DAMP], P->a[A_TAU], n, P->law);
    }
    return PyFloat_FromDouble(low);
}

static PyMethodDef methods[] = {
    {"rule_sums", (PyCFunction)(void (*)(void))rule_sums, METH_FASTCALL,
     "rule_sums(views, W, out, L): quadrature sums of node records; returns the rows' max |.|"},
    {"theta_box", (PyCFunction)(void (*)(void))theta_box, METH_FASTCALL,
     "theta_box(NN, idx, scale, c, lo, hi, inv_span, theta, excess): theta = NN[:, idx] * scale + c and its box excursion"},
    {"positive_definite", (PyCFunction)(void (*)(void))positive_definite, METH_FASTCALL,
     "positive_definite(S, ok): ok[i] = S_i has a Cholesky factorization"},
    {"spd_solve", (PyCFunction)(void (*)(void))spd_solve, METH_FASTCALL,
     "spd_solve(M, K, out[, N1, N2]) -> bool: out = M^-1 K (or M^-1 (K - [N1 N2])) by Cholesky; False if some M_i is not definite"},
    {"schur_definite", (PyCFunction)(void (*)(void))schur_definite, METH_FASTCALL,
     "schur_definite(Jit, E21, E22, V, ok): ok[i] = E22 - V2_i - V2_i^T - F F^T > 0, F = (E21 - V1_i) Jit"},
    {"unit_rows", (PyCFunction)(void (*)(void))unit_rows, METH_FASTCALL,
     "unit_rows(indptr, indices, data, x, out) -> min(out, 1 - out): out = R x, R in compressed-row form"},
    {"affine_apply", (PyCFunction)(void (*)(void))affine_apply, METH_FASTCALL,
     "affine_apply(C0, r, e, idx, val, out): out = (C0 + sum_k r_k C_k) e, C_k by their nonzeros"},
    {"rule_nodes", (PyCFunction)(void (*)(void))rule_nodes, METH_FASTCALL,
     "rule_nodes(S, X, out): out = S [x; x_d], the node states of a fixed rule"},
    {"segment_size", (PyCFunction)(void (*)(void))segment_size, METH_FASTCALL,
     "segment_size(X, inv_scale) -> max_j |X[k + j] - X[j]| inv_scale[j]"},
    {"step_rows", (PyCFunction)(void (*)(void))step_rows, METH_FASTCALL,
     "step_rows(X, q, v, q_d, v_d, a_d, inv_scale) -> h, NaN (a value not finite) or None (not float64 (n,) vectors)"},
    {"exact_plan", (PyCFunction)(void (*)(void))exact_plan, METH_FASTCALL,
     "exact_plan(I, F, n) -> plan: exact_step's layout, validated once"},
    {"exact_step", (PyCFunction)(void (*)(void))exact_step, METH_FASTCALL,
     "exact_step(buf, R, raw, plan, e, Nd, N, M) -> low: G = -M^-1 [N1, N2 + D], R = S x, r corrected"},
    {"step_plan", (PyCFunction)(void (*)(void))step_plan, METH_FASTCALL,
     "step_plan(exact, arrays, ladder, xoff, law, minv, floor, keep) -> plan: a PDC step's buffers, held"},
    {"step_load", (PyCFunction)(void (*)(void))step_load, METH_FASTCALL,
     "step_load(plan, q, v, q_d, v_d, a_d) -> rung k, or -1 (the general path): inputs, size, node states"},
    {"step_finish", (PyCFunction)(void (*)(void))step_finish, METH_FASTCALL,
     "step_finish(plan, k) -> low: rule sums, exact_step, u = F(theta) e and tau; NaN if exact_step declines"},
    {"inner_torque", (PyCFunction)(void (*)(void))inner_torque, METH_FASTCALL,
     "inner_torque(M, X, u, Nd, d, out, law): out = M (a_d - u) + Nd + d v_d (law 1) or M a_d - u + Nd + d v_d (law 0)"},
    {"residual", (PyCFunction)(void (*)(void))residual, METH_FASTCALL,
     "residual(b, dx, tau_d, tau, dN): ||dN - N1 dq - N2 dv||, dN = tau_d - tau written"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernels",
                                    "C kernels of ctpdc.factorization's hot path (optional).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
