/*
 * joint_law.h - per-joint state-feedback law of Albu-Schaeffer & Hirzinger
 * (2001), eq. (6) / (14), for one flexible joint, in two numeric variants
 * compiled from the one source joint_law.c:
 *
 *   jlf_*  floating point (double), the reference;
 *   jlq_*  fixed point, integer only: every signal, gain and intermediate has
 *          a Q format given below; products go through 64-bit accumulators;
 *          every narrowing saturates, nothing wraps.  No malloc, no globals,
 *          no libm, no floating point (it builds with -mgeneral-regs-only).
 *
 * Per cycle (period T), from the sampled sensors q1 (motor position seen at
 * the link), q2 (link position), tau (joint torque sensor, eq. 3) and the
 * robot controller's link set-point q2d and gravity term g = g_i(q2d):
 *
 *   q1d     = q2d + K^-1 g                                         (17)
 *   q1_dot  = a q1_dot  + b (q1  - q1_prev)       derivative filter (7)
 *   tau_dot = a tau_dot + b (tau - tau_prev)      a = Tf/(Tf+T), b = 1/(Tf+T)
 *   tau_m   = K_P (q1d - q1) - K_D (q1_dot - q2d_dot) - K_T K^-1 tau
 *             - K_S K^-1 tau_dot + (K + K_T) K^-1 g + tau_F,comp    (6)
 *
 * q2d_dot is the robot controller's velocity feed-forward (0: eq. (6) exactly,
 * the paper's set-point law); with it, g is the model's torque for the moving
 * set-point (inverse dynamics) rather than gravity alone.
 *   tau_F,comp = (tau_C + mu |tau|) clamp(q1_dot / eps, -1, 1) + d1 q1_dot  (4)
 *   tau_m  saturated to +-tau_max.
 *
 * The filter is a backward difference followed by a first-order low-pass
 * (backward-Euler discretization of s / (Tf s + 1)); Tf = 0 is a pure
 * backward difference.  Filter state lives in the signal domain, so changing
 * gains between cycles (variable gains, Fig. 7) cannot make tau_m jump through
 * stale state: the new gains act on the same current estimates.  What does
 * change at once is the gains times those estimates; jl*_switch_gains turns
 * that step into an offset that fades (bumpless transfer):
 *
 *   tau_m += offset;  offset = switch_decay * offset      every cycle
 *
 * The first valid sample after reset (or after an invalid sample) primes the
 * filter: derivatives are 0 on that cycle and JL_FLAG_NOT_PRIMED is set.
 * An invalid input (non-finite in jlf, JLQ_INVALID in jlq) gives tau_m = 0,
 * JL_FLAG_INVALID_INPUT, leaves the estimates untouched and re-primes on the
 * next valid sample.  Choosing the safe state (brake, hold) is the caller's.
 *
 * Everything between the CDEF markers is also read by cffi (build script),
 * so it holds only typedefs, structs, integer #defines and prototypes.
 */
#ifndef JOINT_LAW_H
#define JOINT_LAW_H

#include <stddef.h>
#include <stdint.h>

/* CDEF BEGIN */

/* Output flags (bit set). */
#define JL_FLAG_SATURATED 1        /* tau_m clamped to +-tau_max */
#define JL_FLAG_INVALID_INPUT 2    /* an input was non-finite / JLQ_INVALID */
#define JL_FLAG_NOT_PRIMED 4       /* filter primed this cycle: derivatives 0 */
#define JL_FLAG_INTERNAL_SAT 8     /* jlq only: an intermediate saturated */
#define JL_FLAG_INPUT_CLIPPED 16   /* set by the host, not the kernel: quantizing
                                      an input to its Q format saturated it */

/* Return codes. */
#define JL_OK 0
#define JL_ERR_NULL -1             /* a NULL pointer was passed */

/* Fixed-point sensor value meaning "no valid sample" (like CANopen's
 * 0x80000000); never a legal reading, since every format is symmetric. */
#define JLQ_INVALID -2147483648

/* ---- Fixed-point formats (Qm.n: value = raw * 2^-n, int32) ------------- */
typedef int32_t q7_24_t;   /* positions, rad:          LSB 5.96e-8, +-128     */
typedef int32_t q11_20_t;  /* velocities, rad/s:       LSB 9.54e-7, +-2048    */
typedef int32_t q15_16_t;  /* torques, N m; 1/s:       LSB 1.53e-5, +-32768   */
typedef int32_t q19_12_t;  /* torque rates, N m/s:     LSB 2.44e-4, +-524288  */
typedef int32_t q23_8_t;   /* K_P N m/rad, K_D, d1 N m s/rad: LSB 3.9e-3, +-8.4e6 */
typedef int32_t q8_23_t;   /* K_T K^-1, dimensionless: LSB 1.19e-7, +-256     */
typedef int32_t q1_30_t;   /* a, mu (-):               LSB 9.31e-10, +-2      */
typedef int32_t qm1_32_t;  /* K_S K^-1, s:             LSB 2.33e-10, +-0.5;
                              wide enough for light wrist axes (0.16 s) and
                              fine enough for K_S = K_T d / k, the value that
                              keeps (36), down to K_T ~ 200 N m/rad at Table 1 */
typedef int32_t qm8_39_t;  /* K^-1 rad/(N m):          LSB 1.82e-12, +-2^-8,
                              so K >= 256 N m/rad is representable            */

/* ---- Floating-point variant: same field names, SI units --------------- */
typedef struct {
    double kp;                 /* K_P, N m/rad */
    double kd;                 /* K_D, N m s/rad */
    double kt_over_k;          /* K_T K^-1, - */
    double ks_over_k;          /* K_S K^-1, s */
    double compliance;         /* K^-1, rad/(N m) */
    double tau_max;            /* motor torque limit, N m, > 0 */
    double friction_coulomb;   /* tau_C compensation, N m; 0 = off */
    double friction_mu;        /* mu compensation, - */
    double friction_viscous;   /* d1 compensation, N m s/rad */
    double friction_inv_band;  /* 1/eps of the sign() ramp, s/rad */
    double filter_a;           /* Tf / (Tf + T), in [0, 1) */
    double filter_b;           /* 1 / (Tf + T), 1/s */
    double switch_decay;       /* exp(-T / T_sw): per-cycle fade of the gain-switch
                                  offset (jl*_switch_gains); 0: switches are hard */
} jlf_params_t;

typedef struct {
    double q1_prev;            /* rad */
    double tau_prev;           /* N m */
    double q1_dot;             /* rad/s */
    double tau_dot;            /* N m/s */
    int32_t primed;
    double e_q1_last;          /* q1d - q1 of the last cycle, rad */
    double q2d_dot_last;       /* q2d_dot of the last cycle, rad/s */
    double g_last;             /* g of the last cycle, N m */
    double switch_offset;      /* added to tau_m, fading; N m */
} jlf_state_t;

typedef struct {
    double q1;                 /* motor position seen at the link, rad */
    double q2;                 /* link position, rad */
    double tau;                /* joint torque sensor, N m */
    double q2d;                /* link set-point, rad */
    double g;                  /* g_i(q2d) from the robot controller, N m */
    double q2d_dot;            /* velocity feed-forward, rad/s (0: the paper's law) */
} jlf_input_t;

typedef struct {
    double tau_m;              /* motor torque command, N m */
    double q1d;                /* eq. (17), rad */
    double q1_dot;             /* rad/s */
    double tau_dot;            /* N m/s */
    double q2_error;           /* q2d - q2, rad, for status reports */
    uint32_t flags;
} jlf_output_t;

/* ---- Fixed-point variant (same fields, Q formats above) ---------------- */
typedef struct {
    q23_8_t kp;
    q23_8_t kd;
    q8_23_t kt_over_k;
    qm1_32_t ks_over_k;
    qm8_39_t compliance;
    q15_16_t tau_max;                     /* > 0 */
    q15_16_t friction_coulomb;
    q1_30_t friction_mu;
    q23_8_t friction_viscous;
    q15_16_t friction_inv_band;           /* 1/eps, s/rad */
    q1_30_t filter_a;
    q15_16_t filter_b;                    /* 1/s */
    q1_30_t switch_decay;
} jlq_params_t;

typedef struct {
    q7_24_t q1_prev;
    q15_16_t tau_prev;
    q11_20_t q1_dot;
    q19_12_t tau_dot;
    int32_t primed;
    q7_24_t e_q1_last;
    q11_20_t q2d_dot_last;
    q15_16_t g_last;
    q15_16_t switch_offset;
} jlq_state_t;

typedef struct {
    q7_24_t q1;
    q7_24_t q2;
    q15_16_t tau;
    q7_24_t q2d;
    q15_16_t g;
    q11_20_t q2d_dot;
} jlq_input_t;

typedef struct {
    q15_16_t tau_m;
    q7_24_t q1d;
    q11_20_t q1_dot;
    q19_12_t tau_dot;
    q7_24_t q2_error;
    uint32_t flags;
} jlq_output_t;

/* Reset the filter state (next sample primes it).  Returns JL_OK or JL_ERR_NULL. */
int jlf_reset(jlf_state_t *state);
int jlq_reset(jlq_state_t *state);

/* One control cycle of one joint.  Returns JL_OK or JL_ERR_NULL; an invalid
 * input is reported in out->flags, not as an error code. */
int jlf_step(const jlf_params_t *params, jlf_state_t *state,
             const jlf_input_t *in, jlf_output_t *out);
int jlq_step(const jlq_params_t *params, jlq_state_t *state,
             const jlq_input_t *in, jlq_output_t *out);

/* Gains change between cycles from `from` to `to` (variable gains, Fig. 7):
 * bumpless transfer.  Adds to the state's offset the difference of the gain
 * terms of (6) under the two parameter sets at the last cycle's signals, so
 * tau_m goes on from where it was and the difference fades by to->switch_decay
 * a cycle.  Nothing happens before the filter is primed or with switch_decay 0
 * (a hard switch).  Returns JL_OK or JL_ERR_NULL. */
int jlf_switch_gains(const jlf_params_t *from, const jlf_params_t *to, jlf_state_t *state);
int jlq_switch_gains(const jlq_params_t *from, const jlq_params_t *to, jlq_state_t *state);

/* n joints at once over arrays of structs (one call per cycle for a whole
 * arm in the single-process loop).  Returns JL_OK or JL_ERR_NULL. */
int jlf_step_n(size_t n, const jlf_params_t *params, jlf_state_t *state,
               const jlf_input_t *in, jlf_output_t *out);
int jlq_step_n(size_t n, const jlq_params_t *params, jlq_state_t *state,
               const jlq_input_t *in, jlq_output_t *out);

/* Benchmark helpers (joint_law_bench.c, host only): mean ns per call of
 * n_calls steps on a copy of the given state, timed with CLOCK_MONOTONIC. */
double jlf_bench_ns_per_call(const jlf_params_t *params, const jlf_input_t *in,
                             uint32_t n_calls);
double jlq_bench_ns_per_call(const jlq_params_t *params, const jlq_input_t *in,
                             uint32_t n_calls);

/* CDEF END */

#endif /* JOINT_LAW_H */
