/* joint_wire.c - see joint_wire.h.  Compiled with the fixed variant's flags. */
#include "joint_wire.h"
#include "frame_layout.h"

/* The kernel's Q formats, which the wire carries as they are (C99: no
 * _Static_assert; a negative array size stops the build instead). */
#define Q7_24_PER_RAD (1L << 24)
#define Q15_16_PER_NM (1L << 16)
typedef char jlw_positions_are_q7_24[
    (FRAME_SENSORS_Q1_COUNTS_PER_RAD == Q7_24_PER_RAD
     && FRAME_SENSORS_Q2_COUNTS_PER_RAD == Q7_24_PER_RAD
     && FRAME_STATUS_Q2_COUNTS_PER_RAD == Q7_24_PER_RAD
     && FRAME_STATUS_Q2_INVALID == JLQ_INVALID) ? 1 : -1];
typedef char jlw_plant_torques_are_q15_16[
    (FRAME_SENSORS_TAU_COUNTS_PER_NM == Q15_16_PER_NM
     && FRAME_MOTOR_TORQUE_TAU_M_COUNTS_PER_NM == Q15_16_PER_NM
     && FRAME_STATUS_TAU_COUNTS_PER_NM == FRAME_STATUS_TAU_M_COUNTS_PER_NM
     && FRAME_STATUS_TAU_MAX == FRAME_STATUS_TAU_M_MAX) ? 1 : -1];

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
    /* tau * counts / 2^16, exactly, then half to even */
    const int64_t scaled = (int64_t)tau * FRAME_STATUS_TAU_COUNTS_PER_NM;
    int64_t quotient = scaled / Q15_16_PER_NM;
    int64_t rest = scaled % Q15_16_PER_NM;
    if (rest < 0) {                 /* floor division */
        quotient -= 1;
        rest += Q15_16_PER_NM;
    }
    if (rest > Q15_16_PER_NM / 2 || (rest == Q15_16_PER_NM / 2 && (quotient & 1))) {
        quotient += 1;
    }
    if (quotient > FRAME_STATUS_TAU_MAX) {
        return FRAME_STATUS_TAU_MAX;
    }
    if (quotient < -FRAME_STATUS_TAU_MAX) {
        return -FRAME_STATUS_TAU_MAX;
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
    in.q1 = (cycle->refused & JLW_REFUSED_Q1) ? JLQ_INVALID
            : get_i32(sensors + FRAME_SENSORS_Q1_OFFSET);
    q2 = (cycle->refused & JLW_REFUSED_Q2) ? JLQ_INVALID
         : get_i32(sensors + FRAME_SENSORS_Q2_OFFSET);
    in.q2 = q2;
    in.tau = (cycle->refused & JLW_REFUSED_TAU) ? JLQ_INVALID
             : get_i32(sensors + FRAME_SENSORS_TAU_OFFSET);
    in.q2d = cycle->q2d;
    in.g = cycle->g;
    in.q2d_dot = cycle->q2d_dot;
    rc = jlq_step(params, state, &in, out);
    if (rc != JL_OK) {
        return rc;
    }
    out->flags |= cycle->host_flags;

    put_u16(motor_torque + FRAME_MOTOR_TORQUE_CYCLE16_OFFSET, cycle->cycle16);
    motor_torque[FRAME_MOTOR_TORQUE_FLAGS_OFFSET] = (unsigned char)(out->flags & 0xFFu);
    motor_torque[FRAME_MOTOR_TORQUE_CONTROL_OFFSET] = 0;     /* no brake */
    put_i32(motor_torque + FRAME_MOTOR_TORQUE_TAU_M_OFFSET, out->tau_m);

    put_u16(status + FRAME_STATUS_CYCLE16_OFFSET, cycle->cycle16);
    status[FRAME_STATUS_STATE_OFFSET] = cycle->state;
    status[FRAME_STATUS_FLAGS_OFFSET] = (unsigned char)(out->flags & 0xFFu);
    put_i32(status + FRAME_STATUS_Q2_OFFSET, q2);   /* JLQ_INVALID is the wire's marker too */
    put_u16(status + FRAME_STATUS_TAU_OFFSET,
            (uint32_t)(in.tau == JLQ_INVALID ? FRAME_STATUS_TAU_INVALID
                       : jlw_status_torque(in.tau)) & 0xFFFFu);
    put_u16(status + FRAME_STATUS_TAU_M_OFFSET, (uint32_t)jlw_status_torque(out->tau_m) & 0xFFFFu);
    return JL_OK;
}
