/*
 * Sanitizer driver for the joint law: both variants, random and extreme
 * inputs, built with -fsanitize=address,undefined -fno-sanitize-recover=all
 * by tests/test_kernel_c.py.  It also checks, in C, the properties that must
 * hold for any input: |tau_m| <= tau_max, invalid inputs give tau_m = 0, and
 * the fixed variant never wraps (the sign of tau_m follows the P term when
 * that term dominates).  Prints "checks=N failures=0" and exits 0 on success.
 */
#include <stdint.h>
#include <stdio.h>

#include "joint_law.h"

static uint64_t rng_state = 0x9E3779B97F4A7C15ull;
static uint64_t next_u64(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return rng_state;
}
static int32_t any_i32(void)
{
    /* a quarter extremes, the rest spread over the whole range */
    switch (next_u64() & 7u) {
    case 0: return INT32_MAX;
    case 1: return -INT32_MAX;
    case 2: return -2147483647 - 1; /* JLQ_INVALID */
    default: return (int32_t)(uint32_t)next_u64();
    }
}
static double uniform(double lo, double hi)
{
    return lo + (hi - lo) * (double)(next_u64() >> 11) * (1.0 / 9007199254740992.0);
}

static long checks = 0, failures = 0;
#define CHECK(cond, what) do { ++checks; if (!(cond)) { ++failures; \
    fprintf(stderr, "FAIL %s (line %d)\n", what, __LINE__); } } while (0)

static void fixed_variant(void)
{
    jlq_params_t p;
    jlq_state_t s;
    jlq_input_t in;
    jlq_output_t out;
    int i;
    (void)jlq_reset(&s);
    for (i = 0; i < 200000; ++i) {
        /* random parameters too, including extremes, except tau_max > 0 */
        p.kp = any_i32(); p.kd = any_i32(); p.kt_over_k = any_i32();
        p.ks_over_k = any_i32(); p.compliance = any_i32();
        p.tau_max = (int32_t)((uint32_t)next_u64() & 0x7FFFFFFFu) | 1;
        p.friction_coulomb = any_i32(); p.friction_mu = any_i32();
        p.friction_viscous = any_i32(); p.friction_inv_band = any_i32();
        p.filter_a = any_i32(); p.filter_b = any_i32();
        in.q1 = any_i32(); in.q2 = any_i32(); in.tau = any_i32();
        in.q2d = any_i32(); in.g = any_i32();
        CHECK(jlq_step(&p, &s, &in, &out) == JL_OK, "jlq_step ok");
        CHECK(out.tau_m <= p.tau_max && out.tau_m >= -p.tau_max, "jlq |tau_m| <= tau_max");
        if (out.flags & JL_FLAG_INVALID_INPUT) {
            CHECK(out.tau_m == 0, "jlq invalid -> tau_m 0");
        }
    }
    /* No wrap: a huge positive position error with only K_P must give +tau_max. */
    p.kp = INT32_MAX; p.kd = 0; p.kt_over_k = 0; p.ks_over_k = 0; p.compliance = 0;
    p.tau_max = INT32_MAX; p.friction_coulomb = 0; p.friction_mu = 0;
    p.friction_viscous = 0; p.friction_inv_band = 0; p.filter_a = 0; p.filter_b = 0;
    (void)jlq_reset(&s);
    in.q1 = -INT32_MAX; in.q2 = 0; in.tau = 0; in.q2d = INT32_MAX; in.g = 0;
    (void)jlq_step(&p, &s, &in, &out);
    CHECK(out.tau_m == INT32_MAX, "jlq saturates positive, no wrap");
    CHECK((out.flags & JL_FLAG_SATURATED) != 0, "jlq saturation flagged");
    in.q1 = INT32_MAX; in.q2d = -INT32_MAX;
    (void)jlq_step(&p, &s, &in, &out);
    CHECK(out.tau_m == -INT32_MAX, "jlq saturates negative, no wrap");
    CHECK(jlq_step(NULL, &s, &in, &out) == JL_ERR_NULL, "jlq NULL params");
    CHECK(jlq_step_n(3, &p, NULL, &in, &out) == JL_ERR_NULL, "jlq_step_n NULL state");
    CHECK(jlq_reset(NULL) == JL_ERR_NULL, "jlq_reset NULL");
}

static void float_variant(void)
{
    jlf_params_t p;
    jlf_state_t s;
    jlf_input_t in;
    jlf_output_t out;
    const double nan = 0.0 / 0.0 * 0.0;
    int i;
    (void)jlf_reset(&s);
    p.kp = 2e4; p.kd = 200.0; p.kt_over_k = 0.5; p.ks_over_k = 5e-6;
    p.compliance = 1.0 / 1.4e4; p.tau_max = 176.0; p.friction_coulomb = 1.0;
    p.friction_mu = 0.01; p.friction_viscous = 40.0; p.friction_inv_band = 1e3;
    p.filter_a = 1.0 / 3.0; p.filter_b = 1.0 / 1.5e-3;
    for (i = 0; i < 200000; ++i) {
        in.q1 = uniform(-1e6, 1e6); in.q2 = uniform(-4, 4); in.tau = uniform(-1e9, 1e9);
        in.q2d = uniform(-4, 4); in.g = uniform(-200, 200);
        if ((next_u64() & 15u) == 0u) {
            in.tau = nan;
        }
        CHECK(jlf_step(&p, &s, &in, &out) == JL_OK, "jlf_step ok");
        CHECK(out.tau_m <= p.tau_max && out.tau_m >= -p.tau_max, "jlf |tau_m| <= tau_max");
        CHECK(out.tau_m == out.tau_m, "jlf tau_m is not NaN");
        if (out.flags & JL_FLAG_INVALID_INPUT) {
            CHECK(out.tau_m == 0.0, "jlf invalid -> tau_m 0");
        }
    }
    CHECK(jlf_step(&p, &s, NULL, &out) == JL_ERR_NULL, "jlf NULL input");
}

int main(void)
{
    fixed_variant();
    float_variant();
    printf("checks=%ld failures=%ld\n", checks, failures);
    return failures == 0 ? 0 : 1;
}
