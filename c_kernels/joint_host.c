/*
 * joint_host.c - SI <-> Q conversions of the fixed-point kernel's signals on the
 * host (see joint_host.h).  Bit for bit numpy's rint/clip formulation they
 * replace: nearbyint rounds ties to even in the default rounding mode.
 */
#include <math.h>

#include "joint_host.h"

static int32_t quantize(double scaled, uint32_t *clipped)
{
    if (!isfinite(scaled)) {
        return (int32_t)JLQ_INVALID;
    }
    if (scaled > (double)INT32_MAX) {
        *clipped = JL_FLAG_INPUT_CLIPPED;
        return INT32_MAX;
    }
    if (scaled < -(double)INT32_MAX) {
        *clipped = JL_FLAG_INPUT_CLIPPED;
        return -INT32_MAX;
    }
    return (int32_t)nearbyint(scaled);
}

int jlh_quantize(size_t n, const double *si, double scale, int32_t *raw, uint32_t *clipped)
{
    size_t i;
    if (si == NULL || raw == NULL || clipped == NULL) {
        return JL_ERR_NULL;
    }
    for (i = 0; i < n; ++i) {
        uint32_t c = 0u;
        raw[i] = quantize(si[i] * scale, &c);
        clipped[i] = c;
    }
    return JL_OK;
}

int jlh_quantize_inputs(size_t n, const double *signals, const double *scales,
                        jlq_input_t *in, uint32_t *clipped)
{
    size_t i;
    if (signals == NULL || scales == NULL || in == NULL || clipped == NULL) {
        return JL_ERR_NULL;
    }
    for (i = 0; i < n; ++i) {
        uint32_t c = 0u;
        in[i].q1 = quantize(signals[i] * scales[0], &c);
        in[i].q2 = quantize(signals[n + i] * scales[1], &c);
        in[i].tau = quantize(signals[2 * n + i] * scales[2], &c);
        in[i].q2d = quantize(signals[3 * n + i] * scales[3], &c);
        in[i].g = quantize(signals[4 * n + i] * scales[4], &c);
        in[i].q2d_dot = quantize(signals[5 * n + i] * scales[5], &c);
        clipped[i] = c;
    }
    return JL_OK;
}

int jlh_outputs_to_si(size_t n, const jlq_output_t *out, const double *lsbs,
                      double *si, uint32_t *flags)
{
    size_t i;
    if (out == NULL || lsbs == NULL || si == NULL || flags == NULL) {
        return JL_ERR_NULL;
    }
    for (i = 0; i < n; ++i) {
        si[i] = (double)out[i].tau_m * lsbs[0];
        si[n + i] = (double)out[i].q1d * lsbs[1];
        si[2 * n + i] = (double)out[i].q1_dot * lsbs[2];
        si[3 * n + i] = (double)out[i].tau_dot * lsbs[3];
        si[4 * n + i] = (double)out[i].q2_error * lsbs[4];
        flags[i] |= out[i].flags;
    }
    return JL_OK;
}
