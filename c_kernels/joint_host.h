/*
 * joint_host.h - the host's side of the fixed-point kernel: SI signals into the
 * kernel's Q formats and its outputs back, for n joints in one call (the
 * single-process loop and the joint bank).  Floating point, so not part of the
 * integer-only DSP kernel; the scales come from the caller (joint_dsp.kernel's
 * Q_FORMATS), so the formats are stated once.
 */
#ifndef JOINT_HOST_H
#define JOINT_HOST_H

#include <stddef.h>
#include <stdint.h>

#include "joint_law.h"

/* CDEF BEGIN */

/* n SI values of one signal -> raw[i] = round(si[i] * scale) to nearest (ties to
 * even), saturated to +-INT32_MAX (never wraps), JLQ_INVALID for a non-finite one;
 * clipped[i] = JL_FLAG_INPUT_CLIPPED where it saturated, else 0.
 * Returns JL_OK or JL_ERR_NULL. */
int jlh_quantize(size_t n, const double *si, double scale, int32_t *raw, uint32_t *clipped);

/* signals: 6 rows of n doubles in SI (q1, q2, tau, q2d, g, q2d_dot: jlq_input_t's field
 * order); scales: 2^frac of each row's Q format; each quantized as jlh_quantize
 * does.  clipped[i] is JL_FLAG_INPUT_CLIPPED where one of joint i's inputs
 * saturated, else 0.  Returns JL_OK or JL_ERR_NULL. */
int jlh_quantize_inputs(size_t n, const double *signals, const double *scales,
                        jlq_input_t *in, uint32_t *clipped);

/* out: n kernel outputs; lsbs: 2^-frac of tau_m, q1d, q1_dot, tau_dot, q2_error.
 * si: 5 rows of n doubles (raw * LSB, in that order); flags[i] |= out[i].flags.
 * Returns JL_OK or JL_ERR_NULL. */
int jlh_outputs_to_si(size_t n, const jlq_output_t *out, const double *lsbs,
                      double *si, uint32_t *flags);

/* CDEF END */

#endif /* JOINT_HOST_H */
