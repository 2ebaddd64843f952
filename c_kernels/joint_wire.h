/*
 * joint_wire.h - one fixed-point cycle of a joint DSP on its bus payloads.
 *
 * The bus already carries the kernel's Q formats (positions Q7.24, plant
 * torques Q15.16), so a joint answers SENSORS(k) the embedded way: the
 * received integers go straight into jlq_step and its integer outputs
 * straight into the outgoing MOTOR_TORQUE(k) and STATUS(k) payloads, with no
 * conversion to SI units in between.  Integer only, like jlq_*: no malloc, no
 * globals, no libm, no floating point.
 *
 * Payloads are little endian; their lengths, offsets, scales and markers come
 * from frame_layout.h, which tools/make_dbc.py generates from the frame table
 * the Python codec uses (robot_bus/frames.py).  The wire's formats are the
 * kernel's: positions Q7.24 (SENSORS q1, q2; STATUS q2), plant torques Q15.16
 * (SENSORS tau, MOTOR_TORQUE tau_m); STATUS torques are 0.01 N m.
 *
 * What stays with the host: which SENSORS answers which COMMAND, whether a
 * reading is plausible (``refused``), the set-point it may follow, and the
 * safe state.  A braking answer is not this function's: the host sends it.
 */
#ifndef JOINT_WIRE_H
#define JOINT_WIRE_H

#include "joint_law.h"

/* CDEF BEGIN */

/* Readings the host refused (implausible): the kernel sees JLQ_INVALID, STATUS
 * carries the wire's invalid marker. */
#define JLW_REFUSED_Q1 1
#define JLW_REFUSED_Q2 2
#define JLW_REFUSED_TAU 4

typedef struct {
    uint16_t cycle16;      /* the cycle both answers carry */
    uint8_t state;         /* the joint's state byte for STATUS */
    uint8_t refused;       /* JLW_REFUSED_* */
    q7_24_t q2d;           /* the set-point the law follows this cycle */
    q15_16_t g;            /* its feed-forward torque */
    q11_20_t q2d_dot;      /* its velocity feed-forward */
    uint32_t host_flags;   /* ORed into the kernel's flags (JL_FLAG_INPUT_CLIPPED) */
} jlw_cycle_t;

/* Read SENSORS, step the law, write MOTOR_TORQUE (control 0: no brake) and
 * STATUS.  ``out`` gets the kernel's outputs (flags include host_flags).
 * Returns JL_OK or JL_ERR_NULL. */
int jlw_step(const jlq_params_t *params, jlq_state_t *state,
             const unsigned char *sensors, const jlw_cycle_t *cycle,
             unsigned char *motor_torque, unsigned char *status, jlq_output_t *out);

/* A Q15.16 torque as STATUS carries it (FRAME_STATUS_TAU_COUNTS_PER_NM),
 * rounded half to even, saturated to +-FRAME_STATUS_TAU_MAX. */
int32_t jlw_status_torque(q15_16_t tau);

/* CDEF END */

#endif /* JOINT_WIRE_H */
