/* rk4.c - see rk4.h. */
#include "rk4.h"

#include <math.h>

static void spring(const pfj_params_t *p, const double *xt, double *tau, double *tau_s)
{
    size_t n = p->n, i;
    for (i = 0; i < n; i++) {
        double t = p->stiffness[i] * (xt[i] - xt[n + i]);
        tau[i] = t;
        tau_s[i] = p->damping[i] * (xt[2 * n + i] - xt[3 * n + i]) + t;
    }
}

void pfj_substep_begin(const pfj_work_t *w)
{
    size_t i, m = 4 * w->params->n;
    for (i = 0; i < m; i++)
        w->xt[i] = w->x[i];
    spring(w->params, w->xt, w->tau, w->tau_s);
}

/* numpy's minimum / maximum: NaN wins, a tie gives the second operand */
static double np_min(double a, double b) { return (a < b || a != a) ? a : b; }
static double np_max(double a, double b) { return (a > b || a != a) ? a : b; }

void pfj_stage(const pfj_work_t *w, int32_t stage, double h, const double *q2_dd)
{
    const pfj_params_t *p = w->params;
    size_t n = p->n, m = 4 * n, i;
    const double *xt = w->xt;
    double *k = w->k[stage];
    for (i = 0; i < n; i++) {
        double v1 = xt[2 * n + i];
        double a1 = w->tau_m[i] - w->tau_s[i];    /* net rotor torque n */
        if (p->friction) {
            double fmax = fabs(w->tau[i]) * p->mu[i] + p->coulomb[i];
            double stick = p->b_stick[i] * v1 + a1;
            double tau_f;
            stick = np_max(np_min(stick, fmax), -fmax);
            if (fabs(v1) > p->eps)
                tau_f = copysign(fmax, v1) + p->viscous[i] * v1;
            else
                tau_f = stick;
            a1 = a1 - tau_f;
        }
        a1 = a1 * p->inv_inertia[i];
        k[i] = v1;                                /* q1_dot */
        k[n + i] = xt[3 * n + i];                 /* q2_dot */
        k[2 * n + i] = a1;
        k[3 * n + i] = q2_dd[i];
        if (p->braked[i]) {
            k[i] = 0.0;
            k[2 * n + i] = 0.0;
        }
    }
    if (stage < 3) {
        /* stages 1, 2 at x + k h/2, stage 3 at x + k h (as numpy: k * step, then + x) */
        double step = stage == 2 ? h : 0.5 * h;
        for (i = 0; i < m; i++)
            w->xt[i] = k[i] * step + w->x[i];
        spring(p, w->xt, w->tau, w->tau_s);
    } else {
        const double *k1 = w->k[0], *k2 = w->k[1], *k3 = w->k[2], *k4 = w->k[3];
        double h6 = h / 6.0;
        for (i = 0; i < m; i++) {
            double acc = (k2[i] + k3[i]) * 2.0;
            acc = acc + k1[i];
            acc = acc + k4[i];
            w->x[i] = w->x[i] + acc * h6;
        }
    }
}
