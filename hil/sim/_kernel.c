/*
 * Compiled closed-loop kernel of the offline simulator (hil.sim.kernel).
 *
 * One run at a time, one step at a time, the very arithmetic of the Python
 * objects (hil/control/pid.py, q_filter.py, cdob.py, modified_cdob.py, smith.py,
 * fsp.py, rcdob.py, lti.py, robust_filter.py, delay_estimator.py, hil/model.py,
 * hil/delay.py), in the same order, so the traces equal
 * hil.sim.closed_loop.simulate's to rounding (tests/test_kernel.py). Built with
 * -ffp-contract=off: no fused multiply-adds, no reassociation, so the C
 * expression order below is the evaluation order. The one freedom left is the
 * order inside numpy's matrix products (BLAS), a few ulp per step.
 *
 * Per step k (hil/sim/closed_loop.py):
 *   e_y[k], states[k] = x                                 what the caller asked to record
 *   y      = back_line(Qm(x[3] + noise[k]), back[k])      measurement through the bus
 *   rho_c  = rho[k] or back-delayed rho[k]                curvature the controller knows
 *   D_k    = CMD_AGE of the newest TRACKING_AUX received  loop delay the ECU observes (estimator)
 *   u      = controller(y, rho_c)                         (steer[k] = u)
 *   u_p    = fwd_line(Qc(u), fwd[k])                      command through the bus
 *   x      = A x + b_u u_p + b_rho rho[k] + B_w w[k]      the plant (DiscretePlant: own
 *                                                         parameters, actuator lag, disturbances)
 *
 * Adding a controller: one enum value, one *_update function, one case in
 * ctrl_update and in run_one (and its parameters in hil_ctrl, filled by
 * hil/sim/kernel_pack.py). A plant input: a row of hil_plant.b_w and its column in
 * hil_run.w. A delay model: nothing (it arrives as a per-step table).
 *
 * The delay estimator (DelayEstimator: midhinge of a window) runs here; when its
 * estimate moves, a Smith predictor takes the new delay, and the filtered
 * predictors ask the caller's design function for the new filter (the exact
 * rational design of hil/control/robust_filter.py, in Python) and go on.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define HIL_KERNEL_ABI 4
#define HIL_Q_MAX 8    /* largest Q-filter order */
#define HIL_NX_MAX 5   /* plant states: Eq. 5's four, plus the applied angle of an actuator lag */
#define HIL_W_MAX 3    /* disturbance inputs: steering offset, M_zd, F_y */
#define HIL_LAG_MAX 8  /* largest robust-filter order m (NormalizedLag) */

enum { HIL_PID = 0, HIL_CDOB = 1, HIL_CDOB_PID = 2, HIL_SMITH = 3, HIL_FSP = 4, HIL_RCDOB = 5 };
enum { HIL_OK = 0, HIL_ENOMEM = -1, HIL_EPARAM = -2, HIL_EDESIGN = -3 };

/* The controller's nominal model (hil.model.DiscreteModel): x' = a x + b_u u + b_rho rho, a row-major. */
typedef struct {
    double a[16];
    double b_u[4];
    double b_rho[4];
} hil_lti4;

/* The plant (hil.model.DiscretePlant.step_matrix): x' = a x + b_u u + b_rho rho + sum_e b_w[e] w_e,
   n = 4 or 5 states (a row-major with stride HIL_NX_MAX), n_w = 0 or 3 disturbance inputs. */
typedef struct {
    int64_t n, n_w;
    double a[HIL_NX_MAX * HIL_NX_MAX];
    double b_u[HIL_NX_MAX];
    double b_rho[HIL_NX_MAX];
    double b_w[HIL_W_MAX][HIL_NX_MAX];
} hil_plant;

typedef struct {
    int64_t kind;
    /* PID of Eq. (9) as hil.control.pid.PidController holds it */
    double kp, ki_dt, kd_gain, d_pole;
    double max_angle_rad, max_rate_rad_s, dt_s;
    /* nominal model G_n (CDOB, Smith, the robust CDOB's curvature models) */
    hil_lti4 model;
    /* Q filter (transposed DF-II, hil.control.q_filter.QFilter) */
    int64_t q_order;
    double q_b[HIL_Q_MAX + 1], q_a[HIL_Q_MAX + 1];
    /* predictors: round-trip delay d (steps) and the longest one a new estimate may give */
    int64_t delay_steps, max_delay_steps;
    /* filtered predictors (fsp.py, rcdob.py): NormalizedLag order m and gain 1 - alpha, the weights T
       and FIR numerator p_bar of delay d, the longest p_bar any delay gives (history length) */
    int64_t lag_order;
    double lag_gain;
    double weights[3];
    const double *p_bar;
    int64_t p_len, p_capacity;
    /* robust_filter.DeintegratedModel */
    double de_a2_t[4], de_b_z[2], de_c_g[2], de_e_1, de_e_0;
    /* robust CDOB: the tail a[1:] of D_q (AllPole) and the curvature delay b (steps) */
    int64_t dq_order;
    double dq_tail[HIL_Q_MAX];
    int64_t curvature_delay_steps;
    /* delay estimator (hil.control.delay_estimator.DelayEstimatorSpec), est_on = 0 for none; the plant
       reports no CMD_AGE from est_age_none steps on (hil.can.enums.CMD_AGE_NONE) */
    int64_t est_on, est_window, est_every, est_min, est_max, est_hysteresis, est_age_none;
} hil_ctrl;

/* What the bus does to a value: clip to [lo, hi], round((v - offset) / scale) * scale + offset. */
typedef struct {
    int64_t on, clip;
    double scale, offset, lo, hi;
} hil_quant;

typedef struct {
    hil_plant plant;
    hil_ctrl ctrl;
    int64_t id;                   /* passed to the design function */
    const double *rho;            /* plant curvature, one per step */
    const int64_t *fwd;           /* ECU->plant delay (steps) at step k: fwd[k * fwd_stride] */
    int64_t fwd_stride, fwd_max;
    const int64_t *back;          /* plant->ECU delay (steps) */
    int64_t back_stride, back_max;
    int64_t measured_rho;         /* controller's curvature as received (delayed by rho_delay) */
    const int64_t *rho_delay;     /* its delay (steps) at step k: rho_delay[k * rho_stride] */
    int64_t rho_stride, rho_max;
    const double *noise;          /* additive e_y measurement noise, one per step, or NULL */
    const double *w;              /* disturbance inputs, n_steps x 3, or NULL */
    double *states;               /* n_steps x 4 (x before the step), or NULL */
    double *e_y;                  /* n_steps (x[3] before the step), or NULL */
    double *steer;                /* n_steps (command as sent), or NULL */
} hil_run;

/* The filter of delay d: writes weights[3] and p_bar[0..len), returns len (<= capacity) or < 0 on error. */
typedef int64_t (*hil_design_fn)(int64_t run_id, int64_t delay_steps, double *weights, double *p_bar,
                                 int64_t capacity);

/* numpy's maximum/minimum: NaN propagates (C's fmax/fmin would drop it). */
static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }

static inline double quantize(const hil_quant *q, double v)
{
    if (!q->on) return v;
    if (q->clip) v = np_min(np_max(v, q->lo), q->hi);
    return nearbyint((v - q->offset) / q->scale) * q->scale + q->offset;   /* np.round: ties to even */
}

/* ---- signal blocks --------------------------------------------------------------------------------- */

/* hil.delay.DelayLine: push, then read the sample pushed `steps` ago (0 before the first push).
   `pos` is k mod len, kept by increment (a division per access would cost more than the whole step);
   0 <= steps < len is checked by the caller (hil.sim.kernel.step_table, the estimator's bound). */
typedef struct { double *buf; int64_t len, pos; } ring;

static inline double ring_push_read(ring *r, double v, int64_t steps)
{
    r->buf[r->pos] = v;
    int64_t i = r->pos - steps;
    if (i < 0) i += r->len;
    if (++r->pos == r->len) r->pos = 0;
    return r->buf[i];
}

/* hil.control.lti.History: a doubled ring, newest at buf[pos] (and buf[pos + len]). */
typedef struct { double *buf; int64_t len, pos; } hist;

static inline void hist_push(hist *h, double v)
{
    h->pos = h->pos == 0 ? h->len - 1 : h->pos - 1;
    h->buf[h->pos] = v;
    h->buf[h->pos + h->len] = v;
}

/* History.dot: sum_i b[i] q[k-i], four partial sums (numpy's einsum sums in SIMD lanes too). */
static inline double hist_dot(const hist *h, const double *b, int64_t n)
{
    const double *q = h->buf + h->pos;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int64_t i = 0;
    for (; i + 4 <= n; i += 4) {
        s0 = s0 + q[i] * b[i];
        s1 = s1 + q[i + 1] * b[i + 1];
        s2 = s2 + q[i + 2] * b[i + 2];
        s3 = s3 + q[i + 3] * b[i + 3];
    }
    for (; i < n; i++) s0 = s0 + q[i] * b[i];
    return (s0 + s1) + (s2 + s3);
}

/* hil.model.DiscreteModel.step: out_j = sum_i x_i a[j][i] + u b_u[j] + rho b_rho[j], four states, rows of
   `a` `stride` apart (4: the controller's model, HIL_NX_MAX: the plant without lag or disturbances). */
static inline __attribute__((always_inline)) void step4(const double *a, const int64_t stride, const double *b_u,
                                                        const double *b_rho, double *x, double u, double rho)
{
    double y[4];
    for (int j = 0; j < 4; j++) {
        const double *r = a + stride * j;
        y[j] = x[0] * r[0] + x[1] * r[1] + x[2] * r[2] + x[3] * r[3] + u * b_u[j] + rho * b_rho[j];
    }
    x[0] = y[0]; x[1] = y[1]; x[2] = y[2]; x[3] = y[3];
}

static inline void lti4_step(const hil_lti4 *m, double *x, double u, double rho)
{
    step4(m->a, 4, m->b_u, m->b_rho, x, u, rho);
}

static inline void plant4_step(const hil_plant *p, double *x, double u, double rho)
{
    step4(p->a, HIL_NX_MAX, p->b_u, p->b_rho, x, u, rho);
}

/* hil.model.DiscretePlant.step: any state count (the lag's fifth state) and the disturbance rows. */
static inline void plant_step(const hil_plant *p, double *x, double u, double rho, const double *w)
{
    double y[HIL_NX_MAX];
    const int64_t n = p->n;
    for (int64_t j = 0; j < n; j++) {
        const double *a = p->a + HIL_NX_MAX * j;
        double v = x[0] * a[0];
        for (int64_t i = 1; i < n; i++) v = v + x[i] * a[i];
        v = v + u * p->b_u[j] + rho * p->b_rho[j];
        for (int64_t e = 0; e < p->n_w; e++) v = v + w[e] * p->b_w[e][j];
        y[j] = v;
    }
    memcpy(x, y, (size_t)n * sizeof(double));
}

/* hil.control.q_filter.QFilter.update (order 2, the Table 2 filter, unrolled; any other order looped) */
static inline double q_update(const hil_ctrl *c, double *z, double u)
{
    const double *b = c->q_b, *a = c->q_a;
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

/* hil.control.lti.AllPole: q = x - sum_i a[i+1] q[k-1-i]; past[0] the newest. */
static inline double allpole_update(const hil_ctrl *c, double *past, double x)
{
    const int64_t n = c->dq_order;
    double s = 0.0;
    for (int64_t i = 0; i < n; i++) s = s + past[i] * c->dq_tail[i];
    double q = x - s;
    for (int64_t i = n - 1; i > 0; i--) past[i] = past[i - 1];
    past[0] = q;
    return q;
}

/* hil.control.lti.NormalizedLag: m unity-gain lags in increment form; out = (s_m, D1, D2). */
typedef struct { double s[HIL_LAG_MAX], d1; } nlag;

static inline void nlag_update(const hil_ctrl *c, nlag *l, double x, double out[3])
{
    const double g = c->lag_gain;
    double prev = x, inc = 0.0, inc_prev = 0.0;
    for (int64_t j = 0; j < c->lag_order; j++) {
        inc_prev = inc;
        inc = g * (prev - l->s[j]);
        l->s[j] = l->s[j] + inc;
        prev = l->s[j];
    }
    out[0] = prev;
    out[1] = inc;
    out[2] = g * (inc_prev - l->d1);
    l->d1 = inc;
}

/* hil.control.robust_filter.DeintegratedModel: g[k] from the single-track states z[k-2]. */
typedef struct { double z[2], u2, u1; } deint;

static inline double deint_output(const hil_ctrl *c, const deint *d)
{
    return (d->z[0] * c->de_c_g[0] + d->z[1] * c->de_c_g[1]) + c->de_e_1 * d->u2 + c->de_e_0 * d->u1;
}

static inline void deint_push(const hil_ctrl *c, deint *d, double u)
{
    const double *a = c->de_a2_t;
    double z0 = (d->z[0] * a[0] + d->z[1] * a[2]) + d->u2 * c->de_b_z[0];
    double z1 = (d->z[0] * a[1] + d->z[1] * a[3]) + d->u2 * c->de_b_z[1];
    d->z[0] = z0;
    d->z[1] = z1;
    d->u2 = d->u1;
    d->u1 = u;
}

/* ---- controllers ------------------------------------------------------------------------------------- */

typedef struct {
    /* PID */
    double integral, derivative, output, e_prev;
    int first;
    /* Q filters: the CDOB's (the robust CDOB's Q Y), and the robust CDOB's Q rho */
    double qz[HIL_Q_MAX], qz_rho[HIL_Q_MAX];
    /* nominal model (CDOB, Smith) */
    double xn[4];
    ring smith;
    /* filtered predictors: the filter of the current delay, histories and lags */
    double weights[3];
    double *p_bar;
    int64_t p_len;
    deint g;
    hist h;                                   /* fsp: H^m g; rcdob: H^m G_de U / D_q */
    nlag lag_h, lag_y, lag_rho;               /* fsp: lag_h on g, lag_y on Y */
    double ap_y[HIL_Q_MAX], ap_u[HIL_Q_MAX], ap_rho[HIL_Q_MAX];  /* rcdob: 1 / D_q of Y, G_de U, rho */
    double *rho_lines;                        /* rcdob: z^-b L(rho / D_q), 3 rings of b + 1 */
    int64_t rho_pos;
    double x_rho[4][4];                       /* rcdob: G_rho models driven by Q rho, z^-b (s_m, D1, D2) */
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

/* hil.control.cdob.StandardCdob / hil.control.modified_cdob.ModifiedCdob */
static inline double cdob_update(const hil_ctrl *c, ctrl_state *s, double y, double rho_model)
{
    double y_fb = y + q_update(c, s->qz, s->xn[3] - y);
    double u = pid_update(c, s, y_fb);
    lti4_step(&c->model, s->xn, u, rho_model);
    return u;
}

/* hil.control.smith.SmithPredictor */
static inline double smith_update(const hil_ctrl *c, ctrl_state *s, double y)
{
    double yn = s->xn[3];
    double yn_delayed = ring_push_read(&s->smith, yn, c->delay_steps);
    double u = pid_update(c, s, y + yn - yn_delayed);
    lti4_step(&c->model, s->xn, u, 0.0);
    return u;
}

/* hil.control.fsp.FilteredSmithPredictor.update */
static inline double fsp_update(const hil_ctrl *c, ctrl_state *s, double y)
{
    double t[3], l[3];
    nlag_update(c, &s->lag_h, deint_output(c, &s->g), t);
    hist_push(&s->h, t[0]);
    nlag_update(c, &s->lag_y, y, l);
    double f_y = s->weights[0] * l[0] + s->weights[1] * l[1] + s->weights[2] * l[2];
    double u = pid_update(c, s, f_y + hist_dot(&s->h, s->p_bar, s->p_len));
    deint_push(c, &s->g, u);
    return u;
}

/* hil.control.rcdob.RobustModifiedCdob.update */
static inline double rcdob_update(const hil_ctrl *c, ctrl_state *s, double y, double rho)
{
    const double *w = s->weights;
    double l[3], t[3];
    nlag_update(c, &s->lag_y, allpole_update(c, s->ap_y, y), l);
    double f_y = w[0] * l[0] + w[1] * l[1] + w[2] * l[2];
    nlag_update(c, &s->lag_h, allpole_update(c, s->ap_u, deint_output(c, &s->g)), t);
    hist_push(&s->h, t[0]);
    double b_rho = s->x_rho[0][3] - (w[0] * s->x_rho[1][3] + w[1] * s->x_rho[2][3] + w[2] * s->x_rho[3][3]);
    double q_y = q_update(c, s->qz, y);
    double y_fb = y - q_y + (f_y + hist_dot(&s->h, s->p_bar, s->p_len) + b_rho);
    double u = pid_update(c, s, y_fb);
    deint_push(c, &s->g, u);
    /* z^-b L(rho / D_q): three rings of b + 1, push then read b ago (History.window(b + 1)[..., -1]) */
    double r3[3];
    nlag_update(c, &s->lag_rho, allpole_update(c, s->ap_rho, rho), r3);
    const int64_t len = c->curvature_delay_steps + 1;
    int64_t old = s->rho_pos + 1 == len ? 0 : s->rho_pos + 1;   /* the slot pushed b steps ago */
    double inputs[4];
    inputs[0] = q_update(c, s->qz_rho, rho);
    for (int j = 0; j < 3; j++) {
        s->rho_lines[j * len + s->rho_pos] = r3[j];
        inputs[j + 1] = s->rho_lines[j * len + (len == 1 ? s->rho_pos : old)];
    }
    s->rho_pos = old;
    for (int j = 0; j < 4; j++) lti4_step(&c->model, s->x_rho[j], 0.0, inputs[j]);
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
    case HIL_FSP: return fsp_update(c, s, y);
    case HIL_RCDOB: return rcdob_update(c, s, y, rho);
    default: return NAN;
    }
}

/* ---- delay estimator (hil.control.delay_estimator.DelayEstimator) ------------------------------------ */

/* The window as a ring of samples (negative: none) and a histogram of the valid ones over
   0..max: the order statistics x_(ceil(n/4)), x_(ceil(3n/4)) the object finds by sorting. */
typedef struct {
    int64_t *ring, *count;
    int64_t k, n, estimate;
} estimator;

static int64_t order_statistic(const estimator *e, int64_t max, int64_t rank)   /* rank-th smallest, 1-based */
{
    int64_t seen = 0;
    for (int64_t v = 0; v <= max; v++) {
        seen += e->count[v];
        if (seen >= rank) return v;
    }
    return max;
}

/* DelayEstimator.observe: 1 if the estimate moved. */
static int estimator_observe(const hil_ctrl *c, estimator *e, int64_t s)
{
    if (s > c->est_max) s = -1;               /* rejected: not counted */
    int64_t slot = e->k % c->est_window;
    int64_t old = e->ring[slot];
    if (old >= 0) { e->count[old]--; e->n--; }
    e->ring[slot] = s;
    if (s >= 0) { e->count[s]++; e->n++; }
    e->k++;
    if (e->k % c->est_every) return 0;
    if (e->n < c->est_min) return 0;
    int64_t q1 = order_statistic(e, c->est_max, (e->n + 3) / 4);
    int64_t q3 = order_statistic(e, c->est_max, (3 * e->n + 3) / 4);
    int64_t mid = (q1 + q3 + 1) / 2;
    int64_t dead = c->est_hysteresis > 1 ? c->est_hysteresis : 1;
    if (llabs(mid - e->estimate) < dead) return 0;
    e->estimate = mid;
    return 1;
}

/* What the ECU observes (hil.sim.closed_loop._observed_loop_delay): the ECU's command of step m names the
   plant step of the e_y it used, echo(m) = max(m - b(m), 0); the plant reports at step n = k + 1, in
   TRACKING_AUX.CMD_AGE, the loop delay of the command it applied over [k, k+1], m = k - f(k):
   CMD_AGE = k - echo(m) (none before a first command or from CMD_AGE_NONE on); the ECU observes the
   CMD_AGE of the newest TRACKING_AUX received (sent at k - aux(k)) once, when it is newer. -1: nothing new. */
typedef struct { int64_t *echo, *age, observed; } echo_line;

static inline int64_t observed_loop_delay(const hil_ctrl *c, echo_line *e, int64_t k, int64_t f_k, int64_t b_k,
                                          int64_t aux_k)
{
    e->echo[k] = k - b_k > 0 ? k - b_k : 0;
    int64_t m = k - f_k;
    int64_t reported = m >= 0 ? k - e->echo[m] : -1;
    e->age[k + 1] = reported < c->est_age_none ? reported : -1;
    int64_t n_aux = k - aux_k;
    if (n_aux <= e->observed || n_aux < 0) return -1;
    e->observed = n_aux;
    return e->age[n_aux];
}

/* LateralController.observe_loop_delay -> set_delay_steps(estimate), from this step's update on. */
static int set_delay(const hil_run *r, hil_ctrl *c, ctrl_state *s, int64_t d, hil_design_fn design)
{
    c->delay_steps = d;
    if (c->kind != HIL_FSP && c->kind != HIL_RCDOB) return HIL_OK;
    if (design == NULL) return HIL_EDESIGN;
    double weights[3];   /* the state's address does not escape to the callback */
    int64_t n = design(r->id, d, weights, s->p_bar, c->p_capacity);
    if (n < 1 || n > c->p_capacity) return HIL_EDESIGN;
    memcpy(s->weights, weights, sizeof weights);
    s->p_len = n;
    return HIL_OK;
}

/* ---- the loop ---------------------------------------------------------------------------------------- */

typedef struct { ring fwd, back, rho; } bus_lines;

/* The step loop of one run. Always inlined with constant `kind` and `plain`, so the compiler emits one
   branch-free loop per controller for the paper's case (plant = model, no quantizer, noise, measured
   curvature or estimator), and one general loop per controller. */
static inline __attribute__((always_inline)) int run_loop(const hil_run *r, hil_ctrl *c, ctrl_state *s,
                                                          estimator *est, echo_line *echo, bus_lines *lines,
                                                          int64_t n_steps,
                                                          const hil_quant *qm, const hil_quant *qc,
                                                          hil_design_fn design, const int64_t kind, const int plain)
{
    double x[HIL_NX_MAX] = {0.0, 0.0, 0.0, 0.0, 0.0};
    /* restrict: the records written never alias the loop's state (so it stays in registers) */
    double *restrict states = r->states, *restrict e_y = r->e_y, *restrict steer = r->steer;
    for (int64_t k = 0; k < n_steps; k++) {
        if (states) memcpy(states + 4 * k, x, 4 * sizeof(double));
        if (e_y) e_y[k] = x[3];
        double rho_k = r->rho[k];
        int64_t d_back = r->back[k * r->back_stride];
        double y_sent = x[3];
        if (!plain) {
            if (r->noise) y_sent = y_sent + r->noise[k];
            y_sent = quantize(qm, y_sent);
        }
        double y = ring_push_read(&lines->back, y_sent, d_back);
        double rho_c = rho_k;
        if (!plain && r->measured_rho)
            rho_c = ring_push_read(&lines->rho, rho_k, r->rho_delay[k * r->rho_stride]);
        if (!plain && est) {
            int64_t loop_delay = observed_loop_delay(c, echo, k, r->fwd[k * r->fwd_stride], d_back,
                                                     r->rho_delay[k * r->rho_stride]);
            if (estimator_observe(c, est, loop_delay)) {
                int rc = set_delay(r, c, s, est->estimate, design);
                if (rc) return rc;
            }
        }
        double u = ctrl_update(c, s, y, rho_c, kind);
        if (steer) steer[k] = u;
        double u_sent = plain ? u : quantize(qc, u);
        double u_plant = ring_push_read(&lines->fwd, u_sent, r->fwd[k * r->fwd_stride]);
        if (plain) plant4_step(&r->plant, x, u_plant, rho_k);
        else plant_step(&r->plant, x, u_plant, rho_k, r->w ? r->w + HIL_W_MAX * k : NULL);
    }
    return HIL_OK;
}

#define HIL_LOOP(kind)                                                                              \
    (plain ? run_loop(r, &c, &s, est, &echo, &lines, n_steps, qm, qc, design, kind, 1)             \
           : run_loop(r, &c, &s, est, &echo, &lines, n_steps, qm, qc, design, kind, 0))

static int ring_alloc(ring *r, int64_t max_steps)
{
    r->len = max_steps + 1;
    r->pos = 0;
    r->buf = calloc((size_t)r->len, sizeof(double));
    return r->buf != NULL;
}

static int valid(const hil_run *r)
{
    const hil_ctrl *c = &r->ctrl;
    const hil_plant *p = &r->plant;
    int filtered = c->kind == HIL_FSP || c->kind == HIL_RCDOB;
    if (c->kind < HIL_PID || c->kind > HIL_RCDOB || c->q_order < 1 || c->q_order > HIL_Q_MAX) return 0;
    if (p->n < 4 || p->n > HIL_NX_MAX || (p->n_w != 0 && p->n_w != HIL_W_MAX) || (p->n_w && !r->w)) return 0;
    if (c->delay_steps < 0 || c->delay_steps > c->max_delay_steps) return 0;
    if (filtered && (c->lag_order < 2 || c->lag_order > HIL_LAG_MAX || c->p_len < 1 || c->p_len > c->p_capacity
                     || !c->p_bar || c->dq_order < 0 || c->dq_order > HIL_Q_MAX || c->curvature_delay_steps < 0))
        return 0;
    if (c->est_on && (c->est_window < 1 || c->est_every < 1 || c->est_max < 0 || c->est_min < 1
                      || c->max_delay_steps < c->est_max))
        return 0;
    return 1;
}

/* Simulate one run for n_steps; HIL_OK, or an HIL_E* code. */
static int run_one(const hil_run *r, int64_t n_steps, const hil_quant *qm, const hil_quant *qc, hil_design_fn design)
{
    if (!valid(r)) return HIL_EPARAM;
    hil_ctrl c = r->ctrl;   /* a new delay estimate changes the run's delay: a copy per run */
    ctrl_state s;
    memset(&s, 0, sizeof s);
    s.first = 1;
    bus_lines lines = {{0}, {0}, {0}};
    estimator e = {0}, *est = c.est_on ? &e : NULL;
    echo_line echo = {NULL, NULL, -1};
    int filtered = c.kind == HIL_FSP || c.kind == HIL_RCDOB;
    int ok = ring_alloc(&lines.fwd, r->fwd_max) && ring_alloc(&lines.back, r->back_max)
             && ring_alloc(&lines.rho, r->rho_max)
             && ring_alloc(&s.smith, c.kind == HIL_SMITH ? c.max_delay_steps : 0);
    if (ok && filtered) {
        s.h.len = c.p_capacity;
        s.h.buf = calloc((size_t)(2 * s.h.len), sizeof(double));
        s.p_bar = malloc((size_t)c.p_capacity * sizeof(double));
        s.rho_lines = calloc((size_t)(3 * (c.curvature_delay_steps + 1)), sizeof(double));
        ok = s.h.buf && s.p_bar && s.rho_lines;
        if (ok) {
            memcpy(s.p_bar, c.p_bar, (size_t)c.p_len * sizeof(double));
            memcpy(s.weights, c.weights, sizeof s.weights);
            s.p_len = c.p_len;
        }
    }
    if (ok && est) {
        e.ring = malloc((size_t)c.est_window * sizeof(int64_t));
        e.count = calloc((size_t)(c.est_max + 1), sizeof(int64_t));
        echo.echo = calloc((size_t)(n_steps > 0 ? n_steps : 1), sizeof(int64_t));
        echo.age = malloc((size_t)(n_steps + 1) * sizeof(int64_t));
        ok = e.ring && e.count && echo.echo && echo.age;
        if (ok) for (int64_t i = 0; i < c.est_window; i++) e.ring[i] = -1;
        if (ok) for (int64_t i = 0; i <= n_steps; i++) echo.age[i] = -1;
        e.estimate = c.delay_steps;
    }
    int rc = ok ? HIL_OK : HIL_ENOMEM;
    if (ok) {
        int plain = !(qm->on || qc->on || r->noise || r->measured_rho || est || r->plant.n != 4 || r->plant.n_w);
        switch (c.kind) {   /* adding a controller: one more case */
        case HIL_PID: rc = HIL_LOOP(HIL_PID); break;
        case HIL_CDOB: rc = HIL_LOOP(HIL_CDOB); break;
        case HIL_CDOB_PID: rc = HIL_LOOP(HIL_CDOB_PID); break;
        case HIL_SMITH: rc = HIL_LOOP(HIL_SMITH); break;
        case HIL_FSP: rc = HIL_LOOP(HIL_FSP); break;
        case HIL_RCDOB: rc = HIL_LOOP(HIL_RCDOB); break;
        }
    }
    free(lines.fwd.buf);
    free(lines.back.buf);
    free(lines.rho.buf);
    free(s.smith.buf);
    free(s.h.buf);
    free(s.p_bar);
    free(s.rho_lines);
    free(e.ring);
    free(e.count);
    free(echo.echo);
    free(echo.age);
    return rc;
}

/* ---- exported (ctypes) ---------------------------------------------------------------------------- */

int64_t hil_kernel_abi(void) { return HIL_KERNEL_ABI; }

#ifndef HIL_KERNEL_SOURCE_HASH
#define HIL_KERNEL_SOURCE_HASH ""
#endif
/* SHA-256 of this file as the build saw it: the loader refuses a binary built from other source. */
const char *hil_kernel_source_hash(void) { return HIL_KERNEL_SOURCE_HASH; }

int64_t hil_kernel_sizeof_run(void) { return (int64_t)sizeof(hil_run); }

/* Run runs[0..n_runs) for n_steps each; returns 0, or the first failing run's error code.
   `design` (may be NULL without filtered predictors under an estimator) gives a new delay's filter. */
int64_t hil_kernel_run(const hil_run *runs, int64_t n_runs, int64_t n_steps, const hil_quant *meas,
                       const hil_quant *cmd, hil_design_fn design)
{
    for (int64_t i = 0; i < n_runs; i++) {
        int rc = run_one(runs + i, n_steps, meas, cmd, design);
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
