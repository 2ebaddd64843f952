/*
 * joint_law_bench.c - host-only timing of the law, so the benchmark measures
 * the C cost without the Python call overhead.  Not part of the DSP kernel.
 */
#define _POSIX_C_SOURCE 199309L
#include <time.h>

#include "joint_law.h"

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* The input is perturbed every call so the compiler cannot hoist the work. */
double jlf_bench_ns_per_call(const jlf_params_t *params, const jlf_input_t *in,
                             uint32_t n_calls)
{
    jlf_state_t state;
    jlf_input_t x = *in;
    jlf_output_t out;
    volatile double sink = 0.0;
    double t0;
    uint32_t i;
    if (params == NULL || in == NULL || n_calls == 0u) {
        return -1.0;
    }
    (void)jlf_reset(&state);
    t0 = now_ns();
    for (i = 0; i < n_calls; ++i) {
        x.q1 = in->q1 + 1e-6 * (double)(i & 255u);
        (void)jlf_step(params, &state, &x, &out);
        sink += out.tau_m;
    }
    (void)sink;
    return (now_ns() - t0) / (double)n_calls;
}

double jlq_bench_ns_per_call(const jlq_params_t *params, const jlq_input_t *in,
                             uint32_t n_calls)
{
    jlq_state_t state;
    jlq_input_t x = *in;
    jlq_output_t out;
    volatile int64_t sink = 0;
    double t0;
    uint32_t i;
    if (params == NULL || in == NULL || n_calls == 0u) {
        return -1.0;
    }
    (void)jlq_reset(&state);
    t0 = now_ns();
    for (i = 0; i < n_calls; ++i) {
        x.q1 = in->q1 + (int32_t)(i & 255u) * 17;
        (void)jlq_step(params, &state, &x, &out);
        sink += out.tau_m;
    }
    (void)sink;
    return (now_ns() - t0) / (double)n_calls;
}
