/*
 * The limit to compare the kernel with: the paper's closed loop (modified CDOB + PID, constant input
 * delay) written as the plainest single-threaded C loop, no generality (one controller, no
 * quantizers, no per-step delay arrays, no state records). Compiled by benchmarks/bench_sim.py with
 * the kernel's flags. p: plant A(16) B_u(4) B_rho(4), model A(16) B_u(4) B_rho(4), kp, ki_dt, kd_gain,
 * d_pole, max_angle, max_step, q_b(3), q_a(3).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static void step(const double *a, const double *bu, const double *br, double *x, double u, double rho)
{
    double y[4];
    for (int j = 0; j < 4; j++)
        y[j] = x[0] * a[4 * j] + x[1] * a[4 * j + 1] + x[2] * a[4 * j + 2] + x[3] * a[4 * j + 3] + u * bu[j] + rho * br[j];
    memcpy(x, y, sizeof y);
}

double ref_run(const double *p, const double *rho, int64_t n, int64_t delay, double *e_y)
{
    const double *pa = p, *pbu = p + 16, *pbr = p + 20, *ma = p + 24, *mbu = p + 40, *mbr = p + 44;
    double kp = p[48], ki_dt = p[49], kd_gain = p[50], d_pole = p[51], max_angle = p[52], max_step = p[53];
    const double *qb = p + 54, *qa = p + 57;
    double x[4] = {0}, xn[4] = {0}, z0 = 0, z1 = 0, integ = 0, deriv = 0, out = 0, e_prev = 0;
    double *buf = calloc((size_t)delay + 1, sizeof(double));
    int64_t pos = 0;
    for (int64_t k = 0; k < n; k++) {
        double y = x[3];
        e_y[k] = y;
        double v = xn[3] - y;                      /* Q filter, transposed DF-II, b0 = 0 */
        double q = z0 + 0.0;
        z0 = qb[1] * v - qa[1] * q + z1;
        z1 = qb[2] * v - qa[2] * q;
        double e = -(y + q);                       /* PID */
        if (k == 0) e_prev = e;
        deriv = d_pole * deriv + kd_gain * (e - e_prev);
        double i2 = integ + ki_dt * e;
        double raw = kp * e + i2 + deriv;
        double lim = raw < out - max_step ? out - max_step : (raw > out + max_step ? out + max_step : raw);
        double u = lim < -max_angle ? -max_angle : (lim > max_angle ? max_angle : lim);
        if (!((raw - u) * e > 0)) integ = i2;
        out = u;
        e_prev = e;
        step(ma, mbu, mbr, xn, u, rho[k]);         /* nominal model with the known curvature */
        buf[pos] = u;                              /* input delay */
        int64_t r = pos - delay;
        if (r < 0) r += delay + 1;
        double u_plant = buf[r];
        if (++pos == delay + 1) pos = 0;
        step(pa, pbu, pbr, x, u_plant, rho[k]);
    }
    free(buf);
    return x[3];
}
