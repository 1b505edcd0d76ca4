/* The raw-mode estimator of node.py, compiled: calibrated counts -> m/s^2, the per-axis
 * [p, v, a] Kalman filter (kalman.py), the rest detector (rest.py), zero-velocity updates,
 * the bias learner, the rewind of lagging ZUPTs and RTS smoothing per motion segment.
 *
 * It is a transcription of the Python path, operation for operation in the same order, so
 * that both give the same estimates (tests/bridge/test_kernel.py holds them to 1e-9; the rest
 * and smoothing decisions, which depend only on the measurements, are identical). node.py owns
 * everything else (timeline, calibration, status, position mode) and falls back to the Python
 * path when this module is not built. State layout: x[axis][state], p[axis][i][j], states
 * p, v, a. Compiled with -ffp-contract=off so that no multiply-add is fused (setup.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define G0 9.80665
#define DIVERGED_VAR 1e12
#define NX 9  /* 3 axes x 3 states */
#define NP 27 /* 3 axes x 3 x 3 */
#define HIST_MIN 32 /* steps held by a resting node; a motion segment grows it, its end hands it to a job */

typedef struct {
    double f_dt; /* dt of the F that led here; 0: identity (no predict yet) */
    double x_prior[NX], p_prior[NP], x_post[NX], p_post[NP];
    double t;
    long long seq;
    int stationary;
} step_t;

/* One ended segment's RTS pass (node.py _SmoothJob): the segment's history ring, handed over
 * whole, smoothed in place backwards, then its estimates go out oldest first. */
typedef struct job {
    struct job *next;
    step_t *steps;
    Py_ssize_t alloc, head, len;
    Py_ssize_t k; /* the next step of the backward pass; < 0: estimates go out */
    Py_ssize_t e; /* the next estimate out */
} job_t;

typedef struct {
    double x[NX], p[NP]; /* the state before this sample */
    double dt, z[3], t;
    long long seq;
} recent_t;

typedef struct {
    PyObject_HEAD
    PyObject *estimate; /* the Estimate class */
    PyObject *node, *filtered, *smoothed;
    /* configuration */
    double qc, zupt_var, bias_walk2, period_s, r[3];
    double zero[3], cpg[3], grav[3], m[9]; /* m: g per count, row-major (a six-position fit) */
    int oversample, smoothing, has_m, smooth_steps;
    /* filter */
    double x[NX], p[NP], f_dt, x_prior[NX], p_prior[NP];
    double bias[3], bias_var[3];
    long long k_prev;
    int have_prev;
    /* rest detector */
    int window, need, stationary;
    double rest_accel, var_bound, rsum[3], rsq[3], *rbuf;
    Py_ssize_t rn, ri, quiet;
    /* rewind ring (window entries) and bias pending ring (window + 1) */
    recent_t *recent;
    Py_ssize_t rec_len, rec_head;
    double *pending;
    Py_ssize_t pend_len, pend_head;
    /* smoothing history: a ring of hist_alloc slots from hist_head, at most hist_max long */
    step_t *hist;
    Py_ssize_t hist_len, hist_alloc, hist_head, hist_max;
    int segment_truncated;
    job_t *jobs, *jobs_tail; /* passes under way, oldest first */
    long long rewinds, bad_values, truncated;
} Core;

/* --- the filter (kalman.py) ------------------------------------------------------------- */

static void predict(Core *c, double dt)
{
    const double f[3][3] = {{1.0, dt, dt * dt / 2}, {0.0, 1.0, dt}, {0.0, 0.0, 1.0}};
    const double q[3][3] = {
        {c->qc * (pow(dt, 5) / 20), c->qc * (pow(dt, 4) / 8), c->qc * (pow(dt, 3) / 6)},
        {c->qc * (pow(dt, 4) / 8), c->qc * (pow(dt, 3) / 3), c->qc * (pow(dt, 2) / 2)},
        {c->qc * (pow(dt, 3) / 6), c->qc * (pow(dt, 2) / 2), c->qc * dt},
    };
    for (int a = 0; a < 3; a++) {
        double *x = c->x + 3 * a, *p = c->p + 9 * a, nx[3], fp[3][3], np_[3][3];
        for (int i = 0; i < 3; i++)
            nx[i] = x[0] * f[i][0] + x[1] * f[i][1] + x[2] * f[i][2];
        memcpy(x, nx, sizeof nx);
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                fp[i][j] = f[i][0] * p[0 * 3 + j] + f[i][1] * p[1 * 3 + j] + f[i][2] * p[2 * 3 + j];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                np_[i][j] = (fp[i][0] * f[j][0] + fp[i][1] * f[j][1] + fp[i][2] * f[j][2]) + q[i][j];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                p[i * 3 + j] = (np_[i][j] + np_[j][i]) * 0.5;
    }
    c->f_dt = dt;
    memcpy(c->x_prior, c->x, sizeof c->x);
    memcpy(c->p_prior, c->p, sizeof c->p);
}

/* Scalar measurement of state `comp` on each axis. */
static void update(Core *c, int comp, const double z[3], const double r[3])
{
    for (int a = 0; a < 3; a++) {
        double *x = c->x + 3 * a, *p = c->p + 9 * a, k[3], old[9];
        memcpy(old, p, sizeof old);
        double s = old[comp * 3 + comp] + r[a];
        for (int i = 0; i < 3; i++)
            k[i] = old[i * 3 + comp] / s;
        double innovation = z[a] - x[comp];
        for (int i = 0; i < 3; i++)
            x[i] = x[i] + k[i] * innovation;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                p[i * 3 + j] = old[i * 3 + j] - k[i] * old[comp * 3 + j];
    }
}

static int diverged(const Core *c)
{
    double total = 0.0, worst = 0.0;
    for (int i = 0; i < NX; i++)
        total += c->x[i];
    double sp = 0.0;
    for (int i = 0; i < NP; i++)
        sp += c->p[i];
    total += sp;
    for (int a = 0; a < 3; a++)
        for (int d = 0; d < 3; d++)
            if (c->p[9 * a + 4 * d] > worst)
                worst = c->p[9 * a + 4 * d];
    return !isfinite(total) || worst > DIVERGED_VAR;
}

/* --- the rest detector (rest.py) -------------------------------------------------------- */

static void rest_reset(Core *c)
{
    memset(c->rbuf, 0, sizeof(double) * 3 * (size_t)c->window);
    memset(c->rsum, 0, sizeof c->rsum);
    memset(c->rsq, 0, sizeof c->rsq);
    c->rn = c->ri = c->quiet = 0;
    c->stationary = 0;
}

static int rest_update(Core *c, const double z[3])
{
    double *old = c->rbuf + 3 * c->ri;
    for (int i = 0; i < 3; i++) {
        c->rsum[i] += z[i] - old[i];
        c->rsq[i] += z[i] * z[i] - old[i] * old[i];
        old[i] = z[i];
    }
    c->ri = (c->ri + 1) % c->window;
    if (c->rn < c->window) {
        c->rn++;
        if (c->rn < c->window)
            return c->stationary;
    }
    double n = (double)c->window, m[3], var = 0.0;
    for (int i = 0; i < 3; i++) {
        m[i] = c->rsum[i] / n;
        double v = c->rsq[i] / n - m[i] * m[i];
        var += v > 0.0 ? v : 0.0;
    }
    double mag = pow(m[0] * m[0] + m[1] * m[1] + m[2] * m[2], 0.5);
    double scale = c->stationary ? 2.0 : 1.0;
    int quiet = var < c->var_bound * scale && mag < c->rest_accel * scale;
    c->quiet = quiet ? c->quiet + 1 : 0;
    c->stationary = c->quiet >= c->need;
    return c->stationary;
}

/* --- history, estimates, RTS ------------------------------------------------------------ */

static step_t *hist_at(Core *c, Py_ssize_t i)
{
    return &c->hist[(c->hist_head + i) % c->hist_alloc];
}

static void mark_truncated(Core *c)
{
    if (!c->segment_truncated) {
        c->segment_truncated = 1;
        c->truncated++;
    }
}

/* node.py _push_history: a full history drops its oldest step; a short ring grows (doubling,
 * never past hist_max), laid out from slot 0 again. */
static int hist_push(Core *c, double t, long long seq, int stationary)
{
    if (c->hist_len >= c->hist_max) {
        mark_truncated(c);
        Py_ssize_t drop = c->hist_len - c->hist_max + 1;
        c->hist_head = (c->hist_head + drop) % c->hist_alloc;
        c->hist_len -= drop;
    }
    if (c->hist_len == c->hist_alloc) {
        Py_ssize_t cap = c->hist_alloc ? 2 * c->hist_alloc : HIST_MIN;
        if (cap > c->hist_max)
            cap = c->hist_max;
        step_t *h;
        if (c->hist_head == 0) { /* not wrapped: realloc, which moves no pages for a large block */
            h = PyMem_Realloc(c->hist, sizeof(step_t) * (size_t)cap);
        } else {
            h = PyMem_Malloc(sizeof(step_t) * (size_t)cap);
            if (h) {
                for (Py_ssize_t i = 0; i < c->hist_len; i++)
                    h[i] = *hist_at(c, i);
                PyMem_Free(c->hist);
            }
        }
        if (!h) {
            PyErr_NoMemory();
            return -1;
        }
        c->hist = h;
        c->hist_alloc = cap;
        c->hist_head = 0;
    }
    step_t *s = hist_at(c, c->hist_len++);
    s->f_dt = c->f_dt;
    memcpy(s->x_prior, c->x_prior, sizeof s->x_prior);
    memcpy(s->p_prior, c->p_prior, sizeof s->p_prior);
    memcpy(s->x_post, c->x, sizeof s->x_post);
    memcpy(s->p_post, c->p, sizeof s->p_post);
    s->t = t;
    s->seq = seq;
    s->stationary = stationary;
    return 0;
}

static PyObject *vec3(const double *x, int stride)
{
    return Py_BuildValue("(ddd)", x[0], x[stride], x[2 * stride]);
}

/* Estimate(node, t, seq, kind, position, velocity, acceleration, std, stationary) */
static int emit(Core *c, PyObject *out, const double *x, const double *p, double t, long long seq,
                PyObject *kind, int stationary)
{
    double std[3];
    for (int a = 0; a < 3; a++) {
        double v = p[9 * a];
        std[a] = sqrt(v > 0.0 ? v : 0.0);
    }
    PyObject *args[9] = {c->node, PyFloat_FromDouble(t), PyLong_FromLongLong(seq), kind, vec3(x, 3), vec3(x + 1, 3),
                         vec3(x + 2, 3), vec3(std, 1), stationary ? Py_True : Py_False};
    PyObject *est = NULL;
    if (args[1] && args[2] && args[4] && args[5] && args[6] && args[7])
        est = PyObject_Vectorcall(c->estimate, args, 9, NULL);
    for (int i = 1; i < 8; i++)
        if (i != 3)
            Py_XDECREF(args[i]);
    if (!est)
        return -1;
    int rc = PyList_Append(out, est);
    Py_DECREF(est);
    return rc;
}

/* Solve B X = R for X (3x3, B symmetric positive definite in practice), partial pivoting as
 * LAPACK's dgesv does. b and rhs are overwritten. */
static void solve3(double b[3][3], double rhs[3][3])
{
    for (int col = 0; col < 3; col++) {
        int piv = col;
        for (int i = col + 1; i < 3; i++)
            if (fabs(b[i][col]) > fabs(b[piv][col]))
                piv = i;
        if (piv != col) {
            for (int j = 0; j < 3; j++) {
                double t = b[col][j];
                b[col][j] = b[piv][j];
                b[piv][j] = t;
                t = rhs[col][j];
                rhs[col][j] = rhs[piv][j];
                rhs[piv][j] = t;
            }
        }
        for (int i = col + 1; i < 3; i++) {
            double m = b[i][col] / b[col][col];
            for (int j = col; j < 3; j++)
                b[i][j] -= m * b[col][j];
            for (int j = 0; j < 3; j++)
                rhs[i][j] -= m * rhs[col][j];
        }
    }
    for (int col = 2; col >= 0; col--)
        for (int j = 0; j < 3; j++) {
            double s = rhs[col][j];
            for (int k = col + 1; k < 3; k++)
                s -= b[col][k] * rhs[k][j];
            rhs[col][j] = s / b[col][col];
        }
}

/* kalman.rts_backward for one step: s (step k) smoothed in place from next (step k + 1, smoothed
 * already). The gain comes from s's unsmoothed posterior, read before s is overwritten. */
static void rts_step(step_t *s, const step_t *next)
{
    double dt = next->f_dt;
    const double f[3][3] = {{1.0, dt, dt * dt / 2}, {0.0, 1.0, dt}, {0.0, 0.0, 1.0}};
    int ident = dt == 0.0;
    for (int a = 0; a < 3; a++) {
        const double *pk = s->p_post + 9 * a;
        double pft[3][3], b[3][3], ct[3][3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                pft[i][j] = ident ? pk[i * 3 + j]
                                  : pk[i * 3 + 0] * f[j][0] + pk[i * 3 + 1] * f[j][1] + pk[i * 3 + 2] * f[j][2];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                b[i][j] = next->p_prior[9 * a + i * 3 + j];
                ct[i][j] = pft[j][i]; /* solve P_prior C^T = (P F^T)^T */
            }
        solve3(b, ct);
        double *xk = s->x_post + 3 * a;
        const double *xk1 = next->x_post + 3 * a;
        double dx[3], gain[3][3];
        for (int i = 0; i < 3; i++)
            dx[i] = xk1[i] - next->x_prior[3 * a + i];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                gain[i][j] = ct[j][i];
        for (int i = 0; i < 3; i++)
            xk[i] += gain[i][0] * dx[0] + gain[i][1] * dx[1] + gain[i][2] * dx[2];
        double *pk_s = s->p_post + 9 * a, d[3][3], gd[3][3];
        const double *pk1 = next->p_post + 9 * a;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                d[i][j] = pk1[i * 3 + j] - next->p_prior[9 * a + i * 3 + j];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                gd[i][j] = gain[i][0] * d[0][j] + gain[i][1] * d[1][j] + gain[i][2] * d[2][j];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                pk_s[i * 3 + j] += gd[i][0] * gain[j][0] + gd[i][1] * gain[j][1] + gd[i][2] * gain[j][2];
    }
}

static step_t *job_at(job_t *j, Py_ssize_t i)
{
    return &j->steps[(j->head + i) % j->alloc];
}

static void job_free(job_t *j)
{
    PyMem_Free(j->steps);
    PyMem_Free(j);
}

/* node.py _advance_smoothing: `budget` steps of the queued passes. */
static int smooth_advance(Core *c, PyObject *out, Py_ssize_t budget)
{
    while (budget > 0 && c->jobs) {
        job_t *j = c->jobs;
        Py_ssize_t m;
        if (j->k >= 0) {
            m = budget < j->k + 1 ? budget : j->k + 1;
            for (Py_ssize_t i = 0; i < m; i++)
                rts_step(job_at(j, j->k - i), job_at(j, j->k - i + 1));
            j->k -= m;
        } else {
            m = budget < j->len - j->e ? budget : j->len - j->e;
            for (Py_ssize_t i = 0; i < m; i++) {
                const step_t *s = job_at(j, j->e + i);
                if (emit(c, out, s->x_post, s->p_post, s->t, s->seq, c->smoothed, s->stationary) < 0)
                    return -1;
            }
            j->e += m;
            if (j->e == j->len) {
                c->jobs = j->next;
                if (!c->jobs)
                    c->jobs_tail = NULL;
                job_free(j);
            }
        }
        budget -= m;
    }
    return 0;
}

/* node.py _smooth: an ended segment's ring goes to a new job whole; the history starts again
 * from the rest sample in a small buffer of its own. */
static int smooth(Core *c, PyObject *out, double t, long long seq, int stationary)
{
    if (c->jobs && smooth_advance(c, out, c->smooth_steps) < 0)
        return -1;
    int was_moving = c->hist_len > 1;
    if (hist_push(c, t, seq, stationary) < 0)
        return -1;
    if (!stationary)
        return 0;
    step_t last = *hist_at(c, c->hist_len - 1);
    if (was_moving || c->hist_alloc > HIST_MIN) {
        step_t *h = PyMem_Malloc(sizeof(step_t) * HIST_MIN);
        job_t *j = was_moving ? PyMem_Malloc(sizeof(job_t)) : NULL;
        if (!h || (was_moving && !j)) {
            PyMem_Free(h);
            PyMem_Free(j);
            PyErr_NoMemory();
            return -1;
        }
        if (j) {
            *j = (job_t){NULL, c->hist, c->hist_alloc, c->hist_head, c->hist_len, c->hist_len - 2, 0};
            if (c->jobs_tail)
                c->jobs_tail->next = j;
            else
                c->jobs = j;
            c->jobs_tail = j;
        } else {
            PyMem_Free(c->hist);
        }
        c->hist = h;
        c->hist_alloc = HIST_MIN;
    }
    c->hist[0] = last; /* the rest sample starts the next segment */
    c->hist_head = 0;
    c->hist_len = 1;
    c->segment_truncated = 0;
    return 0;
}

/* node.py _rewind: re-run the last rest window without its zero-velocity updates. */
static int rewind_rest(Core *c)
{
    Py_ssize_t n = c->rec_len, w = c->window;
    Py_ssize_t first = (c->rec_head - n + w) % w;
    memcpy(c->x, c->recent[first].x, sizeof c->x);
    memcpy(c->p, c->recent[first].p, sizeof c->p);
    Py_ssize_t keep = c->hist_len - n; /* the entry before the re-run ones starts the segment */
    if (keep > 0) {
        step_t s = *hist_at(c, keep - 1);
        c->hist[0] = s;
        c->hist_len = 1;
    } else {
        c->hist_len = 0;
    }
    c->hist_head = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const recent_t *e = &c->recent[(first + i) % w];
        if (e->dt > 0)
            predict(c, e->dt);
        update(c, 2, e->z, c->r);
        if (c->smoothing && hist_push(c, e->t, e->seq, 0) < 0)
            return -1;
    }
    c->rec_len = 0;
    c->pend_len = 0;
    c->rewinds++;
    return 0;
}

static void learn_bias(Core *c, const double z[3])
{
    Py_ssize_t cap = c->window + 1;
    double *slot = c->pending + 3 * ((c->pend_head + c->pend_len) % cap);
    memcpy(slot, z, sizeof(double) * 3);
    c->pend_len++;
    if (c->pend_len > c->window) {
        const double *z_old = c->pending + 3 * c->pend_head;
        c->pend_head = (c->pend_head + 1) % cap;
        c->pend_len--;
        for (int i = 0; i < 3; i++) {
            double gain = c->bias_var[i] / (c->bias_var[i] + c->r[i]);
            c->bias[i] += gain * z_old[i];
            c->bias_var[i] *= 1 - gain;
        }
    }
}

/* --- the Python type -------------------------------------------------------------------- */

static void start(Core *c, double pos_var, const double accel_var[3])
{
    memset(c->x, 0, sizeof c->x);
    memset(c->p, 0, sizeof c->p);
    memset(c->x_prior, 0, sizeof c->x_prior);
    memset(c->p_prior, 0, sizeof c->p_prior);
    for (int a = 0; a < 3; a++) {
        c->p[9 * a + 0] = pos_var;
        c->p[9 * a + 4] = pos_var;
        c->p[9 * a + 8] = accel_var[a];
    }
    c->f_dt = 0.0;
    c->have_prev = 0;
    rest_reset(c);
    c->rec_len = c->rec_head = 0;
    c->pend_len = c->pend_head = 0;
    c->hist_len = 0; /* passes under way go on: their segments ended before */
    c->hist_head = 0;
    c->segment_truncated = 0;
}

static int parse3(PyObject *seq, double out[3], const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (!fast)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != 3) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "%s needs 3 values", what);
        return -1;
    }
    for (int i = 0; i < 3; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

static int Core_init(Core *c, PyObject *args, PyObject *kw)
{
    static char *names[] = {"estimate", "node", "qc", "r", "zupt_var", "bias_walk2", "period_s", "window",
                            "need", "rest_accel", "var_bound", "smoothing", "history_steps", "zero",
                            "counts_per_g", "gravity", "oversample", "bias", "bias_var", "g_per_count",
                            "smooth_steps", NULL};
    PyObject *est, *node, *r, *zero, *cpg, *grav, *bias, *bias_var, *m = Py_None;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$OOdOdddiiddpnOOOiOOOi", names, &est, &node, &c->qc, &r,
                                     &c->zupt_var, &c->bias_walk2, &c->period_s, &c->window, &c->need,
                                     &c->rest_accel, &c->var_bound, &c->smoothing, &c->hist_max, &zero,
                                     &cpg, &grav, &c->oversample, &bias, &bias_var, &m, &c->smooth_steps))
        return -1;
    if (c->hist_max < 2 || c->smooth_steps < 1) {
        PyErr_SetString(PyExc_ValueError, "history_steps must be >= 2 and smooth_steps >= 1");
        return -1;
    }
    c->has_m = m != Py_None;
    if (c->has_m) {
        PyObject *fast = PySequence_Fast(m, "g_per_count");
        if (!fast)
            return -1;
        int bad = PySequence_Fast_GET_SIZE(fast) != 9;
        for (int i = 0; i < 9 && !bad; i++) {
            c->m[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
            bad = c->m[i] == -1.0 && PyErr_Occurred();
        }
        Py_DECREF(fast);
        if (bad) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "g_per_count needs 9 values");
            return -1;
        }
    }
    if (parse3(r, c->r, "r") || parse3(zero, c->zero, "zero") || parse3(cpg, c->cpg, "counts_per_g") ||
        parse3(grav, c->grav, "gravity") || parse3(bias, c->bias, "bias") || parse3(bias_var, c->bias_var, "bias_var"))
        return -1;
    if (c->window < 2 || c->oversample < 1) {
        PyErr_SetString(PyExc_ValueError, "window must be >= 2 and oversample >= 1");
        return -1;
    }
    Py_XSETREF(c->estimate, Py_NewRef(est));
    Py_XSETREF(c->node, Py_NewRef(node));
    Py_XSETREF(c->filtered, PyUnicode_InternFromString("filtered"));
    Py_XSETREF(c->smoothed, PyUnicode_InternFromString("smoothed"));
    PyMem_Free(c->rbuf);
    PyMem_Free(c->recent);
    PyMem_Free(c->pending);
    c->rbuf = PyMem_Calloc((size_t)c->window * 3, sizeof(double));
    c->recent = PyMem_Calloc((size_t)c->window, sizeof(recent_t));
    c->pending = PyMem_Calloc((size_t)(c->window + 1) * 3, sizeof(double));
    if (!c->rbuf || !c->recent || !c->pending || !c->filtered || !c->smoothed) {
        PyErr_NoMemory();
        return -1;
    }
    start(c, 0.0, c->r);
    return 0;
}

static void Core_dealloc(Core *c)
{
    Py_XDECREF(c->estimate);
    Py_XDECREF(c->node);
    Py_XDECREF(c->filtered);
    Py_XDECREF(c->smoothed);
    PyMem_Free(c->rbuf);
    PyMem_Free(c->recent);
    PyMem_Free(c->pending);
    PyMem_Free(c->hist);
    while (c->jobs) {
        job_t *j = c->jobs;
        c->jobs = j->next;
        job_free(j);
    }
    Py_TYPE(c)->tp_free((PyObject *)c);
}

/* step(k, seq, t, sx, sy, sz) -> list of Estimates, or None when the filter diverged (the
 * caller restarts it) ; sums are the RAW_SAMPLE's, k the sample index on the node's timeline. */
static PyObject *Core_step(Core *c, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "step(k, seq, t, sx, sy, sz)");
        return NULL;
    }
    long long k = PyLong_AsLongLong(args[0]), seq = PyLong_AsLongLong(args[1]);
    double t = PyFloat_AsDouble(args[2]), z[3], d[3];
    for (int i = 0; i < 3; i++) /* units.py: mean_counts, then counts_to_mps2 */
        d[i] = PyFloat_AsDouble(args[3 + i]) / c->oversample - c->zero[i];
    for (int i = 0; i < 3; i++) {
        double g = c->has_m ? c->m[3 * i] * d[0] + c->m[3 * i + 1] * d[1] + c->m[3 * i + 2] * d[2] : d[i] / c->cpg[i];
        z[i] = (g - c->grav[i]) * G0 - c->bias[i];
    }
    if (PyErr_Occurred())
        return NULL;
    PyObject *out = PyList_New(0);
    if (!out)
        return NULL;
    if (!(isfinite(z[0]) && isfinite(z[1]) && isfinite(z[2]))) {
        c->bad_values++;
        return out;
    }
    double dt = c->have_prev ? (double)(k - c->k_prev) * c->period_s : 0.0;
    c->k_prev = k;
    c->have_prev = 1;
    int stationary = rest_update(c, z);
    if (!stationary && c->rec_len > 0 && rewind_rest(c) < 0)
        goto fail;
    recent_t before;
    memcpy(before.x, c->x, sizeof before.x);
    memcpy(before.p, c->p, sizeof before.p);
    if (dt > 0) {
        predict(c, dt);
        for (int i = 0; i < 3; i++)
            c->bias_var[i] += c->bias_walk2 * dt;
    }
    update(c, 2, z, c->r);
    if (stationary) {
        const double zero3[3] = {0.0, 0.0, 0.0}, zupt[3] = {c->zupt_var, c->zupt_var, c->zupt_var};
        update(c, 1, zero3, zupt);
        before.dt = dt;
        memcpy(before.z, z, sizeof before.z);
        before.seq = seq;
        before.t = t;
        c->recent[c->rec_head] = before;
        c->rec_head = (c->rec_head + 1) % c->window;
        if (c->rec_len < c->window)
            c->rec_len++;
        learn_bias(c, z);
    }
    if (diverged(c)) {
        Py_DECREF(out);
        Py_RETURN_NONE;
    }
    if (emit(c, out, c->x, c->p, t, seq, c->filtered, stationary) < 0)
        goto fail;
    if (c->smoothing && smooth(c, out, t, seq, stationary) < 0)
        goto fail;
    return out;
fail:
    Py_DECREF(out);
    return NULL;
}

/* restart(pos_var, accel_var): a fresh filter at rest (after divergence); bias is kept. */
static PyObject *Core_restart(Core *c, PyObject *args)
{
    double pos_var, accel_var[3];
    PyObject *av;
    if (!PyArg_ParseTuple(args, "dO", &pos_var, &av) || parse3(av, accel_var, "accel_var"))
        return NULL;
    start(c, pos_var, accel_var);
    Py_RETURN_NONE;
}

/* fix(position, var) -> diverged: an external position measurement (node.py gates it first); the
 * smoother sees it in the last step. True when the filter diverged (the caller restarts it). */
static PyObject *Core_fix(Core *c, PyObject *args)
{
    double z[3], r[3];
    PyObject *zo, *ro;
    if (!PyArg_ParseTuple(args, "OO", &zo, &ro) || parse3(zo, z, "position") || parse3(ro, r, "var"))
        return NULL;
    update(c, 0, z, r);
    c->rec_len = 0; /* node.py _fix: a rewind never goes back before the fix */
    if (c->hist_len > 0) {
        step_t *s = hist_at(c, c->hist_len - 1);
        memcpy(s->x_post, c->x, sizeof c->x);
        memcpy(s->p_post, c->p, sizeof c->p);
    }
    return PyBool_FromLong(diverged(c));
}

/* state() -> (x bytes, p bytes, bias bytes, bias_var bytes), float64 little-endian host order. */
static PyObject *Core_state(Core *c, PyObject *unused)
{
    (void)unused;
    return Py_BuildValue("(y#y#y#y#)", (const char *)c->x, (Py_ssize_t)sizeof c->x, (const char *)c->p,
                         (Py_ssize_t)sizeof c->p, (const char *)c->bias, (Py_ssize_t)sizeof c->bias,
                         (const char *)c->bias_var, (Py_ssize_t)sizeof c->bias_var);
}

/* set_state(x bytes, p bytes): the fix gate's re-anchor, and tests that provoke a blow-up. */
static PyObject *Core_set_state(Core *c, PyObject *args)
{
    Py_buffer x, p;
    if (!PyArg_ParseTuple(args, "y*y*", &x, &p))
        return NULL;
    int ok = x.len == (Py_ssize_t)sizeof c->x && p.len == (Py_ssize_t)sizeof c->p;
    if (ok) {
        memcpy(c->x, x.buf, sizeof c->x);
        memcpy(c->p, p.buf, sizeof c->p);
        c->rec_len = 0; /* a rewind never restores a state from before this one */
    }
    PyBuffer_Release(&x);
    PyBuffer_Release(&p);
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "x must be 9 and p 27 float64 values");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *Core_get_counter(Core *c, void *which)
{
    intptr_t w = (intptr_t)which;
    return PyLong_FromLongLong(w == 1 ? c->rewinds : w == 2 ? c->truncated : c->bad_values);
}

/* set_history_steps(n): a new length cap (node.py set_smoother_budget); a longer history under
 * way loses its oldest steps, counted as truncated. */
static PyObject *Core_set_history_steps(Core *c, PyObject *arg)
{
    Py_ssize_t n = PyLong_AsSsize_t(arg);
    if (n == -1 && PyErr_Occurred())
        return NULL;
    if (n < 2) {
        PyErr_SetString(PyExc_ValueError, "history_steps must be >= 2");
        return NULL;
    }
    c->hist_max = n;
    if (c->hist_len > n) {
        mark_truncated(c);
        c->hist_head = (c->hist_head + c->hist_len - n) % c->hist_alloc;
        c->hist_len = n;
    }
    Py_RETURN_NONE;
}

/* drain() -> the smoothed estimates of every pass under way, all at once (the end of an input). */
static PyObject *Core_drain(Core *c, PyObject *unused)
{
    (void)unused;
    PyObject *out = PyList_New(0);
    if (out && smooth_advance(c, out, PY_SSIZE_T_MAX) < 0)
        Py_CLEAR(out);
    return out;
}

static PyObject *Core_get_pending(Core *c, void *unused)
{
    (void)unused;
    Py_ssize_t n = 0;
    for (const job_t *j = c->jobs; j; j = j->next)
        n += j->len - j->e;
    return PyLong_FromSsize_t(n);
}

static PyObject *Core_get_history(Core *c, void *unused)
{
    (void)unused;
    return PyLong_FromSsize_t(c->hist_len);
}

static PyMethodDef Core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Core_step, METH_FASTCALL, "one RAW_SAMPLE: list of Estimates or None"},
    {"restart", (PyCFunction)Core_restart, METH_VARARGS, "restart(pos_var, accel_var)"},
    {"fix", (PyCFunction)Core_fix, METH_VARARGS, "fix(position, var) -> diverged"},
    {"state", (PyCFunction)Core_state, METH_NOARGS, "(x, p, bias, bias_var) as float64 bytes"},
    {"set_state", (PyCFunction)Core_set_state, METH_VARARGS, "set_state(x, p)"},
    {"set_history_steps", (PyCFunction)Core_set_history_steps, METH_O, "set_history_steps(n)"},
    {"drain", (PyCFunction)Core_drain, METH_NOARGS, "the smoothed estimates of every pass under way"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Core_getset[] = {
    {"rewinds", (getter)Core_get_counter, NULL, "rest ends whose ZUPTs were taken back", (void *)1},
    {"bad_values", (getter)Core_get_counter, NULL, "samples with a non-finite acceleration", NULL},
    {"history", (getter)Core_get_history, NULL, "steps held for the smoother", NULL},
    {"truncated", (getter)Core_get_counter, NULL, "segments smoothed over their newest part only", (void *)2},
    {"pending", (getter)Core_get_pending, NULL, "smoothed estimates of ended segments not out yet", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bridge.pipeline._kernel.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The raw-mode estimator of one node (see node.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Core_init,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", "Compiled raw-mode estimator.", -1, NULL};

PyMODINIT_FUNC PyInit__kernel(void)
{
    if (PyType_Ready(&CoreType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m)
        return NULL;
    if (PyModule_AddObjectRef(m, "Core", (PyObject *)&CoreType) < 0 ||
        PyModule_AddIntConstant(m, "STEP_BYTES", (long)sizeof(step_t)) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
