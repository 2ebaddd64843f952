/*
 * rk4.h - the elementwise part of one RK4 stage of the flexible-joint
 * plant (Spong model, eqs. 1-4 of Albu-Schaeffer & Hirzinger 2001), for the
 * plant process.  The rigid-body part, q2_dd = aba(q2, q2_dot, tau_s), stays
 * Pinocchio's: the caller runs it between pfj_stage_begin and pfj_stage_end.
 *
 * State x of 4n doubles: [q1 (n), q2 (n), q1_dot (n), q2_dot (n)]; each stage
 * derivative k has the same layout: [q1_dot, q2_dot, q1_dd, q2_dd].
 *
 *   tau    = K (q1 - q2)                                   spring (eq. 3)
 *   tau_s  = D (q1_dot - q2_dot) + tau
 *   q1_dd  = (tau_m - tau_s - tau_F) / J                   (eq. 1)
 *   tau_F  = F sign(q1_dot) + d1 q1_dot      |q1_dot| >  eps       (eq. 4)
 *          = clip(n + b q1_dot, -F, F)        |q1_dot| <= eps,
 *            n = tau_m - tau_s,  F = tau_C + mu |tau|,  b = J / T_stick
 *   braked axis: q1_dot = q1_dd = 0 in the derivative.
 *
 * Every operation is the one the numpy formulation performs, in the same
 * order, so the result is the same to the bit (compiled without FMA
 * contraction).  No allocation, no globals.
 */
#ifndef PLANT_RK4_STAGES_H
#define PLANT_RK4_STAGES_H

#include <stddef.h>
#include <stdint.h>

/* CDEF BEGIN */
typedef struct {
    size_t n;
    const double *stiffness;      /* K, N m/rad */
    const double *damping;        /* D, N m s/rad */
    const double *inv_inertia;    /* 1/J, 1/(kg m^2) */
    const double *viscous;        /* d1, N m s/rad */
    const double *coulomb;        /* tau_C, N m */
    const double *mu;             /* torque-dependent friction, - */
    const double *b_stick;        /* J / T_stick, N m s/rad */
    const uint8_t *braked;        /* 1: brake engaged */
    double eps;                   /* stiction band, rad/s */
    int32_t friction;             /* 0: tau_F = 0 */
} pfj_params_t;

/* The buffers of one integration (all owned by the caller). */
typedef struct {
    const pfj_params_t *params;
    double *x;                    /* state, 4n, advanced in place */
    double *xt;                   /* the stage's state, 4n: aba reads q2, q2_dot from it */
    double *tau;                  /* spring torque of the stage, n */
    double *tau_s;                /* tau + D (q1_dot - q2_dot): aba's input, n */
    const double *tau_m;          /* motor torques, held over the step, n */
    double *k[4];                 /* the stage derivatives, 4n each */
} pfj_work_t;

/* Stage 0 of a sub-step: xt = x, and its spring torques. */
void pfj_substep_begin(const pfj_work_t *w);

/* Finish stage s (0..3) with aba's q2_dd of its state; then prepare stage s + 1
 * (its state and spring torques), or after stage 3 advance x by
 * h/6 ((k2 + k3) 2 + k1 + k4). */
void pfj_stage(const pfj_work_t *w, int32_t stage, double h, const double *q2_dd);
/* CDEF END */

#endif /* PLANT_RK4_STAGES_H */
