/*
 * Compiled closed-loop kernel of the offline simulator (hil.sim.kernel).
 *
 * One run at a time, one step at a time, the very arithmetic of the Python
 * objects (hil/control/pid.py, q_filter.py, cdob.py, modified_cdob.py,
 * smith.py, hil/model.py, hil/delay.py), in the same order, so the traces equal
 * hil.sim.closed_loop.simulate's to rounding (tests/test_kernel.py proves
 * <= 1e-12). Built with -ffp-contract=off: no fused multiply-adds, no
 * reassociation, so the C expression order below is the evaluation order.
 *
 * Per step k (hil/sim/closed_loop.py):
 *   states[k] = x
 *   y      = back_line(Qm(x[3]) + noise[k], back[k])   measurement through the bus
 *   rho_c  = rho[k] or back-delayed rho[k]             curvature the controller knows
 *   u      = controller(y, rho_c)                      (steer[k] = u)
 *   u_p    = fwd_line(Qc(u), fwd[k])                   command through the bus
 *   x      = A x + B_u u_p + B_rho rho[k] + sum_e B_e w_e[k]   the plant (Eq. 5, ZOH)
 *
 * Adding a controller: one enum value, one *_update function, one case in
 * ctrl_update and in run_one (and its parameters in hil_ctrl, filled by hil/sim/kernel_pack.py).
 * Adding a plant input: a column in hil_lti4.b_extra and a per-step profile in
 * hil_run.extra (the packer fills both); nothing else changes.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define HIL_KERNEL_ABI 2
#define HIL_Q_MAX 8          /* largest Q-filter order */
#define HIL_EXTRA_MAX 4      /* extra plant input columns (disturbances) */

enum { HIL_PID = 0, HIL_CDOB = 1, HIL_CDOB_PID = 2, HIL_SMITH = 3 };

/* x[k+1] = a x + b_u u + b_rho rho + sum_e b_extra[e] w_e  (a row-major). */
typedef struct {
    double a[16];
    double b_u[4];
    double b_rho[4];
    double b_extra[HIL_EXTRA_MAX][4];
    int64_t n_extra;
} hil_lti4;

typedef struct {
    int64_t kind;
    /* PID of Eq. (9) as hil.control.pid.PidController holds it */
    double kp, ki_dt, kd_gain, d_pole;
    double max_angle_rad, max_rate_rad_s, dt_s;
    /* nominal model G_n (CDOB, Smith) */
    hil_lti4 model;
    /* Q filter (transposed DF-II, hil.control.q_filter.QFilter) */
    int64_t q_order;
    double q_b[HIL_Q_MAX + 1], q_a[HIL_Q_MAX + 1];
    /* Smith predictor: known round-trip delay (steps) */
    int64_t smith_steps;
} hil_ctrl;

/* What the bus does to a value: clip to [lo, hi], round((v - offset) / scale) * scale + offset. */
typedef struct {
    int64_t on, clip;
    double scale, offset, lo, hi;
} hil_quant;

typedef struct {
    hil_lti4 plant;
    hil_ctrl ctrl;
    const double *rho;            /* plant curvature, one per step */
    const int64_t *fwd;           /* ECU->plant delay (steps) at step k: fwd[k * fwd_stride] */
    int64_t fwd_stride, fwd_max;
    const int64_t *back;          /* plant->ECU delay (steps) */
    int64_t back_stride, back_max;
    int64_t measured_rho;         /* controller's curvature as received (delayed by rho_delay) */
    const int64_t *rho_delay;     /* its delay (steps) at step k: rho_delay[k * rho_stride] */
    int64_t rho_stride, rho_max;
    const double *noise;          /* additive e_y measurement noise, or NULL */
    int64_t noise_stride;
    const double *extra[HIL_EXTRA_MAX];  /* per-step extra plant inputs */
    int64_t extra_stride[HIL_EXTRA_MAX];
    double *states;               /* n_steps x 4 (x before the step), or NULL */
    double *steer;                /* n_steps (command as sent), or NULL */
} hil_run;

/* numpy's maximum/minimum: NaN propagates (C's fmax/fmin would drop it). */
static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }

static inline __attribute__((always_inline)) double quantize(const hil_quant *q, double v, const int on)
{
    if (!on) return v;
    if (q->clip) v = np_min(np_max(v, q->lo), q->hi);
    return nearbyint((v - q->offset) / q->scale) * q->scale + q->offset;   /* np.round: ties to even */
}

/* hil.delay.DelayLine: push, then read the sample pushed `steps` ago (0 before the first push).
   `pos` is k mod len, kept by increment (a division per access would cost more than the whole step);
   0 <= steps < len is checked by the caller (hil.sim.kernel.step_table). */
typedef struct { double *buf; int64_t len, pos; } ring;

static inline double ring_push_read(ring *r, double v, int64_t steps)
{
    r->buf[r->pos] = v;
    int64_t i = r->pos - steps;
    if (i < 0) i += r->len;
    if (++r->pos == r->len) r->pos = 0;
    return r->buf[i];
}

/* hil.model.DiscreteModel.step: out_j = sum_i x_i a[j][i] + u b_u[j] + rho b_rho[j] (+ extra). */
static inline void lti4_step(const hil_lti4 *m, double *x, double u, double rho, const double *w)
{
    const double *a = m->a;
    double y0 = x[0] * a[0] + x[1] * a[1] + x[2] * a[2] + x[3] * a[3] + u * m->b_u[0] + rho * m->b_rho[0];
    double y1 = x[0] * a[4] + x[1] * a[5] + x[2] * a[6] + x[3] * a[7] + u * m->b_u[1] + rho * m->b_rho[1];
    double y2 = x[0] * a[8] + x[1] * a[9] + x[2] * a[10] + x[3] * a[11] + u * m->b_u[2] + rho * m->b_rho[2];
    double y3 = x[0] * a[12] + x[1] * a[13] + x[2] * a[14] + x[3] * a[15] + u * m->b_u[3] + rho * m->b_rho[3];
    for (int64_t e = 0; e < m->n_extra; e++) {   /* disturbance columns, after the paper's two inputs */
        y0 = y0 + w[e] * m->b_extra[e][0];
        y1 = y1 + w[e] * m->b_extra[e][1];
        y2 = y2 + w[e] * m->b_extra[e][2];
        y3 = y3 + w[e] * m->b_extra[e][3];
    }
    x[0] = y0; x[1] = y1; x[2] = y2; x[3] = y3;
}

typedef struct {
    /* PID */
    double integral, derivative, output, e_prev;
    int first;
    /* Q filter */
    double qz[HIL_Q_MAX];
    /* nominal model */
    double xn[4];
    ring smith;
} ctrl_state;

/* hil.control.pid.PidController.update */
static inline double pid_update(const hil_ctrl *c, ctrl_state *s, double y)
{
    double e = -y;
    double e_prev = s->first ? e : s->e_prev;
    s->derivative = c->d_pole * s->derivative + c->kd_gain * (e - e_prev);
    double integral = s->integral + c->ki_dt * e;
    double raw = c->kp * e + integral + s->derivative;
    double step = c->max_rate_rad_s * c->dt_s;       /* SteeringLimits.apply */
    double limited = np_min(np_max(raw, s->output - step), s->output + step);
    double out = np_min(np_max(limited, -c->max_angle_rad), c->max_angle_rad);
    if (!((raw - out) * e > 0)) s->integral = integral;   /* conditional integration */
    s->output = out;
    s->e_prev = e;
    s->first = 0;
    return out;
}

/* hil.control.q_filter.QFilter.update (order 2, the Table 2 filter, unrolled; any other order looped) */
static inline double q_update(const hil_ctrl *c, ctrl_state *s, double u)
{
    const double *b = c->q_b, *a = c->q_a;
    double *z = s->qz;
    double y = b[0] != 0.0 ? z[0] + b[0] * u : z[0] + 0.0;
    if (c->q_order == 2) {
        z[0] = b[1] * u - a[1] * y + z[1];
        z[1] = b[2] * u - a[2] * y;
        return y;
    }
    int64_t last = c->q_order - 1;
    for (int64_t i = 0; i < last; i++) z[i] = b[i + 1] * u - a[i + 1] * y + z[i + 1];
    z[last] = b[last + 1] * u - a[last + 1] * y;
    return y;
}

/* hil.control.cdob.StandardCdob / hil.control.modified_cdob.ModifiedCdob */
static inline double cdob_update(const hil_ctrl *c, ctrl_state *s, double y, double rho_model)
{
    double y_fb = y + q_update(c, s, s->xn[3] - y);
    double u = pid_update(c, s, y_fb);
    lti4_step(&c->model, s->xn, u, rho_model, NULL);
    return u;
}

/* hil.control.smith.SmithPredictor */
static inline double smith_update(const hil_ctrl *c, ctrl_state *s, double y)
{
    double yn = s->xn[3];
    double yn_delayed = ring_push_read(&s->smith, yn, c->smith_steps);
    double u = pid_update(c, s, y + yn - yn_delayed);
    lti4_step(&c->model, s->xn, u, 0.0, NULL);
    return u;
}

static inline __attribute__((always_inline)) double ctrl_update(const hil_ctrl *c, ctrl_state *s, double y,
                                                                double rho, const int64_t kind)
{
    switch (kind) {
    case HIL_PID: return pid_update(c, s, y);
    case HIL_CDOB: return cdob_update(c, s, y, 0.0);
    case HIL_CDOB_PID: return cdob_update(c, s, y, rho);
    case HIL_SMITH: return smith_update(c, s, y);
    default: return NAN;
    }
}

static int ring_alloc(ring *r, int64_t max_steps)
{
    r->len = max_steps + 1;
    r->pos = 0;
    r->buf = calloc((size_t)r->len, sizeof(double));
    return r->buf != NULL;
}

/* The step loop of one run. Always inlined with constant `kind` and `quantized`, so the compiler
   emits one branch-free loop per controller and quantizer setting (run_one picks it). */
static inline __attribute__((always_inline)) void run_loop(const hil_run *r, ctrl_state *s, ring *fwd, ring *back,
                                                           ring *rho_line, int64_t n_steps, const hil_quant *qm,
                                                           const hil_quant *qc, const int64_t kind,
                                                           const int quantized)
{
    const hil_ctrl *c = &r->ctrl;
    double x[4] = {0.0, 0.0, 0.0, 0.0};
    double w[HIL_EXTRA_MAX] = {0.0};
    for (int64_t k = 0; k < n_steps; k++) {
        if (r->states) memcpy(r->states + 4 * k, x, sizeof x);
        double rho_k = r->rho[k];
        int64_t d_back = r->back[k * r->back_stride];
        double y_sent = quantize(qm, x[3], quantized && qm->on);
        if (r->noise) y_sent = y_sent + r->noise[k * r->noise_stride];
        double y = ring_push_read(back, y_sent, d_back);
        double rho_c = r->measured_rho ? ring_push_read(rho_line, rho_k, r->rho_delay[k * r->rho_stride]) : rho_k;
        double u = ctrl_update(c, s, y, rho_c, kind);
        if (r->steer) r->steer[k] = u;
        double u_plant = ring_push_read(fwd, quantize(qc, u, quantized && qc->on), r->fwd[k * r->fwd_stride]);
        for (int64_t e = 0; e < r->plant.n_extra; e++) w[e] = r->extra[e][k * r->extra_stride[e]];
        lti4_step(&r->plant, x, u_plant, rho_k, w);
    }
}

#define HIL_LOOP(kind)                                                                                   \
    (quantized ? run_loop(r, &s, &fwd, &back, &rho_line, n_steps, qm, qc, kind, 1)                     \
               : run_loop(r, &s, &fwd, &back, &rho_line, n_steps, qm, qc, kind, 0))

/* Simulate one run for n_steps; 0 on success, -1 if out of memory, -2 on a bad parameter. */
static int run_one(const hil_run *r, int64_t n_steps, const hil_quant *qm, const hil_quant *qc)
{
    const hil_ctrl *c = &r->ctrl;
    if (c->kind < HIL_PID || c->kind > HIL_SMITH || c->q_order < 1 || c->q_order > HIL_Q_MAX
        || r->plant.n_extra < 0 || r->plant.n_extra > HIL_EXTRA_MAX || c->model.n_extra != 0)
        return -2;
    ctrl_state s;
    memset(&s, 0, sizeof s);
    s.first = 1;
    ring fwd = {0}, back = {0}, rho_line = {0};
    int ok = ring_alloc(&fwd, r->fwd_max) && ring_alloc(&back, r->back_max) && ring_alloc(&rho_line, r->rho_max)
             && ring_alloc(&s.smith, c->kind == HIL_SMITH ? c->smith_steps : 0);
    if (ok) {
        int quantized = qm->on || qc->on;
        switch (c->kind) {   /* adding a controller: one more case */
        case HIL_PID: HIL_LOOP(HIL_PID); break;
        case HIL_CDOB: HIL_LOOP(HIL_CDOB); break;
        case HIL_CDOB_PID: HIL_LOOP(HIL_CDOB_PID); break;
        case HIL_SMITH: HIL_LOOP(HIL_SMITH); break;
        }
    }
    free(fwd.buf);
    free(back.buf);
    free(rho_line.buf);
    free(s.smith.buf);
    return ok ? 0 : -1;
}

/* ---- exported (ctypes) ---------------------------------------------------------------------------- */

int64_t hil_kernel_abi(void) { return HIL_KERNEL_ABI; }

#ifndef HIL_KERNEL_SOURCE_HASH
#define HIL_KERNEL_SOURCE_HASH ""
#endif
/* SHA-256 of this file as the build saw it: the loader refuses a binary built from other source. */
const char *hil_kernel_source_hash(void) { return HIL_KERNEL_SOURCE_HASH; }

int64_t hil_kernel_sizeof_run(void) { return (int64_t)sizeof(hil_run); }

/* Run runs[0..n_runs) for n_steps each; returns 0, or the first failing run's error code. */
int64_t hil_kernel_run(const hil_run *runs, int64_t n_runs, int64_t n_steps, const hil_quant *meas,
                       const hil_quant *cmd)
{
    for (int64_t i = 0; i < n_runs; i++) {
        int rc = run_one(runs + i, n_steps, meas, cmd);
        if (rc) return rc;
    }
    return 0;
}

#ifdef HIL_KERNEL_PYMODULE
/* Built by setup.py as a Python extension module (so pip builds and installs it); the functions
   above are called through ctypes from hil/sim/kernel.py. The module itself is empty. */
#include <Python.h>
static struct PyModuleDef hil_kernel_module = {PyModuleDef_HEAD_INIT, "_kernel", NULL, -1, NULL};
PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&hil_kernel_module); }
#endif
