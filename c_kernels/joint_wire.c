/* joint_wire.c - see joint_wire.h.  Compiled with the fixed variant's flags. */
#include "joint_wire.h"

static int32_t get_i32(const unsigned char *p)
{
    uint32_t u = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16
                 | (uint32_t)p[3] << 24;
    /* two's complement without implementation-defined conversion */
    return u <= (uint32_t)INT32_MAX ? (int32_t)u : -(int32_t)(~u) - 1;
}

static void put_u16(unsigned char *p, uint32_t v)
{
    p[0] = (unsigned char)(v & 0xFFu);
    p[1] = (unsigned char)((v >> 8) & 0xFFu);
}

static void put_i32(unsigned char *p, int32_t v)
{
    uint32_t u = (uint32_t)v;
    put_u16(p, u & 0xFFFFu);
    put_u16(p + 2, u >> 16);
}

int32_t jlw_status_torque(q15_16_t tau)
{
    /* tau * 100 / 2^16 = tau * 25 / 2^14, exactly, then half to even */
    const int64_t scaled = (int64_t)tau * 25;
    int64_t quotient = scaled / 16384;
    int64_t rest = scaled % 16384;
    if (rest < 0) {                 /* floor division */
        quotient -= 1;
        rest += 16384;
    }
    if (rest > 8192 || (rest == 8192 && (quotient & 1))) {
        quotient += 1;
    }
    if (quotient > 32767) {
        return 32767;
    }
    if (quotient < -32767) {
        return -32767;
    }
    return (int32_t)quotient;
}

int jlw_step(const jlq_params_t *params, jlq_state_t *state,
             const unsigned char *sensors, const jlw_cycle_t *cycle,
             unsigned char *motor_torque, unsigned char *status, jlq_output_t *out)
{
    jlq_input_t in;
    int32_t q2;
    int rc;
    if (!params || !state || !sensors || !cycle || !motor_torque || !status || !out) {
        return JL_ERR_NULL;
    }
    in.q1 = (cycle->refused & JLW_REFUSED_Q1) ? JLQ_INVALID : get_i32(sensors + 4);
    q2 = (cycle->refused & JLW_REFUSED_Q2) ? JLQ_INVALID : get_i32(sensors + 8);
    in.q2 = q2;
    in.tau = (cycle->refused & JLW_REFUSED_TAU) ? JLQ_INVALID : get_i32(sensors + 12);
    in.q2d = cycle->q2d;
    in.g = cycle->g;
    rc = jlq_step(params, state, &in, out);
    if (rc != JL_OK) {
        return rc;
    }
    out->flags |= cycle->host_flags;

    put_u16(motor_torque, cycle->cycle16);
    motor_torque[2] = (unsigned char)(out->flags & 0xFFu);
    motor_torque[3] = 0;                         /* control: no brake */
    put_i32(motor_torque + 4, out->tau_m);

    put_u16(status, cycle->cycle16);
    status[2] = cycle->state;
    status[3] = (unsigned char)(out->flags & 0xFFu);
    put_i32(status + 4, q2);                     /* JLQ_INVALID is the wire's marker too */
    put_u16(status + 8, (uint32_t)(in.tau == JLQ_INVALID ? JLW_INVALID_INT16
                                   : jlw_status_torque(in.tau)) & 0xFFFFu);
    put_u16(status + 10, (uint32_t)jlw_status_torque(out->tau_m) & 0xFFFFu);
    return JL_OK;
}
