/*
 * joint_law.c - the one source of the per-joint law (see joint_law.h).
 *
 * Compiled twice: with JL_FIXED defined it becomes the integer-only jlq_*
 * variant, without it the double jlf_* reference.  The law is written once
 * below with three macros that differ between the variants:
 *
 *   MUL(a, b, s)  product of two values; fixed: (int64)a*b, rounded right
 *                 shift by s (symmetric, half away from zero); float: a*b.
 *   SAT(x)        narrow an accumulator to a signal; fixed: saturate to
 *                 int32 and flag JL_FLAG_INTERNAL_SAT; float: identity.
 *   Q(x)          a constant in the accumulator's scale (ONE_Q30 etc).
 *   FADE(a, x)    x times a decay factor a < 1; fixed: truncated toward zero.
 *
 * Overflow budget (fixed): every MUL operand is int32, so the 64-bit product
 * is below 2^62 in magnitude, and after a shift by s >= 6 below 2^56; the law
 * sums at most nine such terms, well inside int64.
 */
#include "joint_law.h"

#ifdef JL_FIXED

typedef int64_t acc_t;
typedef q7_24_t pos_t;
typedef q11_20_t vel_t;
typedef q15_16_t trq_t;
typedef q19_12_t trq_rate_t;
typedef jlq_params_t params_t;
typedef jlq_state_t state_t;
typedef jlq_input_t input_t;
typedef jlq_output_t output_t;
#define JL(name) jlq_##name
#define ONE_Q30 ((acc_t)1 << 30)

/* Round-to-nearest (ties away from zero) arithmetic right shift, defined for
 * negative values too (C99 leaves >> of negatives implementation-defined). */
static int64_t rshift_round(int64_t x, unsigned s)
{
    const int64_t half = (int64_t)1 << (s - 1u);
    if (x >= 0) {
        return (x + half) >> s;
    }
    if (x < -INT64_MAX + half) { /* cannot happen with int32 operands */
        x = -INT64_MAX + half;
    }
    return -((-x + half) >> s);
}

static int64_t mul_shift(int32_t a, int32_t b, unsigned s)
{
    return rshift_round((int64_t)a * (int64_t)b, s);
}

/* Saturating narrow to int32; sets JL_FLAG_INTERNAL_SAT when it clamps. */
static int32_t sat32(int64_t x, uint32_t *flags)
{
    if (x > INT32_MAX) {
        *flags |= JL_FLAG_INTERNAL_SAT;
        return INT32_MAX;
    }
    if (x < -INT32_MAX) { /* symmetric: INT32_MIN is JLQ_INVALID */
        *flags |= JL_FLAG_INTERNAL_SAT;
        return -INT32_MAX;
    }
    return (int32_t)x;
}

#define MUL(a, b, s) mul_shift((a), (b), (s))
#define SAT(x) sat32((x), &flags)
/* x * a (a in Q30, 0 <= a < 1) truncated toward zero, so a fading value reaches 0 */
#define FADE(a, x) ((trq_t)(((int64_t)(a) * (x)) / ((int64_t)1 << 30)))

static int input_valid(const input_t *in)
{
    return in->q1 != JLQ_INVALID && in->q2 != JLQ_INVALID
        && in->tau != JLQ_INVALID && in->q2d != JLQ_INVALID
        && in->g != JLQ_INVALID && in->q2d_dot != JLQ_INVALID;
}

#else /* floating-point reference */

#include <math.h>

typedef double acc_t;
typedef double pos_t;
typedef double vel_t;
typedef double trq_t;
typedef double trq_rate_t;
typedef jlf_params_t params_t;
typedef jlf_state_t state_t;
typedef jlf_input_t input_t;
typedef jlf_output_t output_t;
#define JL(name) jlf_##name
#define ONE_Q30 1.0

#define MUL(a, b, s) ((a) * (b))
#define SAT(x) (x)
#define FADE(a, x) ((a) * (x))

static int input_valid(const input_t *in)
{
    return isfinite(in->q1) && isfinite(in->q2) && isfinite(in->tau)
        && isfinite(in->q2d) && isfinite(in->g) && isfinite(in->q2d_dot);
}

#endif

#define ABS(x) ((x) < 0 ? -(x) : (x))

int JL(reset)(state_t *state)
{
    if (state == NULL) {
        return JL_ERR_NULL;
    }
    state->q1_prev = 0;
    state->tau_prev = 0;
    state->q1_dot = 0;
    state->tau_dot = 0;
    state->primed = 0;
    state->e_q1_last = 0;
    state->q2d_dot_last = 0;
    state->g_last = 0;
    state->switch_offset = 0;
    return JL_OK;
}

/* The terms of (6) that the gains scale, in torque scale (Q16); e_v = q1_dot - q2d_dot. */
static acc_t gain_terms(const params_t *p, pos_t e_q1, vel_t e_v, trq_t tau,
                        trq_rate_t tau_dot, trq_t g)
{
    return MUL(p->kp, e_q1, 16)                   /* Q8  * Q24 >> 16 */
         - MUL(p->kd, e_v, 12)                    /* Q8  * Q20 >> 12 */
         - MUL(p->kt_over_k, tau, 23)             /* Q23 * Q16 >> 23 */
         - MUL(p->ks_over_k, tau_dot, 28)         /* Q32 * Q12 >> 28 */
         + MUL(p->kt_over_k, g, 23);              /* K_T K^-1 g of (K + K_T) K^-1 g */
}

int JL(switch_gains)(const params_t *from, const params_t *to, state_t *st)
{
    uint32_t flags = 0;
    acc_t before, after;
    vel_t e_v;
    if (from == NULL || to == NULL || st == NULL) {
        return JL_ERR_NULL;
    }
    if (!st->primed || to->switch_decay == 0) {
        return JL_OK;
    }
    e_v = (vel_t)SAT((acc_t)st->q1_dot - st->q2d_dot_last);
    before = gain_terms(from, st->e_q1_last, e_v, st->tau_prev, st->tau_dot, st->g_last);
    after = gain_terms(to, st->e_q1_last, e_v, st->tau_prev, st->tau_dot, st->g_last);
    st->switch_offset = (trq_t)SAT((acc_t)st->switch_offset + before - after);
    (void)flags;
    return JL_OK;
}

int JL(step)(const params_t *p, state_t *st, const input_t *in, output_t *out)
{
    uint32_t flags = 0;
    pos_t q1d, e_q1;
    acc_t acc, ramp, coulomb;

    if (p == NULL || st == NULL || in == NULL || out == NULL) {
        return JL_ERR_NULL;
    }
    if (!input_valid(in)) {
        st->primed = 0;
        out->tau_m = 0;
        out->q1d = 0;
        out->q1_dot = st->q1_dot;
        out->tau_dot = st->tau_dot;
        out->q2_error = 0;
        out->flags = JL_FLAG_INVALID_INPUT;
        return JL_OK;
    }

    /* (17): reference motor position; Q16 * Q39 >> 31 -> Q24. */
    q1d = SAT((acc_t)in->q2d + MUL(in->g, p->compliance, 31));

    /* (7): derivatives by filtered backward difference.
     * q1: Q24 * Q16 >> 20 -> Q20;  tau: Q16 * Q16 >> 20 -> Q12;  a: Q30. */
    if (!st->primed) {
        st->q1_dot = 0;
        st->tau_dot = 0;
        st->primed = 1;
        flags |= JL_FLAG_NOT_PRIMED;
    } else {
        const pos_t dq1 = SAT((acc_t)in->q1 - st->q1_prev);
        const trq_t dtau = SAT((acc_t)in->tau - st->tau_prev);
        st->q1_dot = (vel_t)SAT(MUL(p->filter_a, st->q1_dot, 30)
                                + MUL(dq1, p->filter_b, 20));
        st->tau_dot = (trq_rate_t)SAT(MUL(p->filter_a, st->tau_dot, 30)
                                      + MUL(dtau, p->filter_b, 20));
    }
    st->q1_prev = in->q1;
    st->tau_prev = in->tau;

    /* (6), accumulated in torque scale (Q16); (K + K_T) K^-1 g = g + K_T K^-1 g.
     * A gain switch's offset fades from here (bumpless transfer). */
    e_q1 = SAT((acc_t)q1d - in->q1);
    acc = gain_terms(p, e_q1, (vel_t)SAT((acc_t)st->q1_dot - in->q2d_dot), in->tau,
                     st->tau_dot, in->g) + (acc_t)in->g + (acc_t)st->switch_offset;
    st->switch_offset = FADE(p->switch_decay, st->switch_offset);
    st->e_q1_last = e_q1;
    st->q2d_dot_last = in->q2d_dot;
    st->g_last = in->g;

    /* (4) friction compensation; sign(q1_dot) as a ramp of width eps so it
     * does not chatter at rest.  ramp: Q20 * Q16 >> 6 -> Q30 in [-1, 1]. */
    ramp = MUL(st->q1_dot, p->friction_inv_band, 6);
    if (ramp > ONE_Q30) {
        ramp = ONE_Q30;
    } else if (ramp < -ONE_Q30) {
        ramp = -ONE_Q30;
    }
    coulomb = (acc_t)p->friction_coulomb + MUL(p->friction_mu, ABS(in->tau), 30);
    acc += MUL(SAT(coulomb), (trq_t)ramp, 30)     /* Q16 * Q30 >> 30 */
         + MUL(p->friction_viscous, st->q1_dot, 12);

    /* Motor limit. */
    if (acc > p->tau_max) {
        acc = p->tau_max;
        flags |= JL_FLAG_SATURATED;
    } else if (acc < -p->tau_max) {
        acc = -p->tau_max;
        flags |= JL_FLAG_SATURATED;
    }

    out->tau_m = (trq_t)acc;
    out->q1d = q1d;
    out->q1_dot = st->q1_dot;
    out->tau_dot = st->tau_dot;
    out->q2_error = SAT((acc_t)in->q2d - in->q2);
    out->flags = flags;
    return JL_OK;
}

int JL(step_n)(size_t n, const params_t *p, state_t *st, const input_t *in,
               output_t *out)
{
    size_t i;
    if (p == NULL || st == NULL || in == NULL || out == NULL) {
        return JL_ERR_NULL;
    }
    for (i = 0; i < n; ++i) {
        (void)JL(step)(&p[i], &st[i], &in[i], &out[i]);
    }
    return JL_OK;
}
