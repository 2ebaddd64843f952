/*
 * c_joint.c - a joint DSP of the robot bus, written from docs/protocol.md alone:
 * raw SocketCAN (CAN FD), no python, none of the project's node code.  What it
 * links is the shipped C kernel: jlq_step through jlw_step (c_kernels/joint_wire.c),
 * which reads the SENSORS payload and writes MOTOR_TORQUE and STATUS, and the
 * generated frame layout (c_kernels/frame_layout.h).
 *
 *   c_joint --config joint-3.conf [--robot vcan0] [--plant vcan1]
 *
 * The config file holds what a board knows of its own drive (key = value lines,
 * see board_config.py, which writes one from a robot-emu run configuration).
 *
 * What it does, as docs/protocol.md states it: boot-up and heartbeat (0x1017); NMT
 * START / STOP / PRE-OPERATIONAL / RESET NODE; the object dictionary over expedited
 * SDO with the abort codes of the protocol; the cycle: COMMAND(k) and SENSORS(k)
 * paired by their cycle counter, the law run on SENSORS(k), MOTOR_TORQUE(k) and
 * STATUS(k) sent; late, stale, duplicated, conflicting, malformed and implausible
 * frames counted and reported by rate-limited EMCYs in the node's cycle slot; HOLD
 * when the master falls silent, BRAKED when the plant does.
 *
 * What it leaves out: the commit checks only that the gains are finite and fit
 * the kernel's fixed-point formats, not the stability conditions (a design tool's
 * job, not a board's), and it keeps no fault record.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <getopt.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "frame_layout.h"
#include "joint_law.h"
#include "joint_wire.h"

/* ---- the protocol (docs/protocol.md) ------------------------------------------ */
/* COMMAND: each axis's fields, one after the other */
#define COMMAND_AXIS_BYTES (FRAME_COMMAND_Q2D_2_OFFSET - FRAME_COMMAND_Q2D_1_OFFSET)

enum { COB_NMT = 0x000, COB_EMCY = 0x080, COB_STATUS = 0x180, COB_COMMAND = 0x200,
       COB_SENSORS = 0x280, COB_MOTOR_TORQUE = 0x300, COB_SDO_RESPONSE = 0x580,
       COB_SDO_REQUEST = 0x600, COB_HEARTBEAT = 0x700 };
enum { CONTROLLER_NODE = 0x10, PLANT_NODE = 0x20 };
enum { ST_PRE_OPERATIONAL = 1, ST_OPERATIONAL = 2, ST_HOLD = 3, ST_BRAKED = 4, ST_STOPPED = 5 };
enum { NMT_START = 1, NMT_STOP = 2, NMT_GO_PRE_OPERATIONAL = 128, NMT_RESET_NODE = 129 };
enum { HB_BOOT_UP = 0, HB_STOPPED = 4, HB_OPERATIONAL = 5, HB_PRE_OPERATIONAL = 127 };
enum { MODE_TRACK = 1, MODE_HOLD = 2 };
enum { EMCY_INVALID_SENSOR_INPUT = 0x5010, EMCY_PARAMETER_REFUSED = 0x6320,
       EMCY_COMMUNICATION_TIMEOUT = 0x8130, EMCY_FRAME_LENGTH = 0x8210,
       EMCY_FRAME_RANGE = 0x8250, EMCY_FRAME_STALE = 0x8260, EMCY_FRAME_CONFLICT = 0x8270,
       EMCY_SETPOINT_OUT_OF_RANGE = 0x8611, EMCY_SETPOINT_JUMP = 0x8612 };
#define ABORT_COMMAND_INVALID 0x05040001u
#define ABORT_READ_ONLY 0x06010002u
#define ABORT_WRITE_ONLY 0x06010001u
#define ABORT_NO_OBJECT 0x06020000u
#define ABORT_LENGTH_MISMATCH 0x06070010u
#define ABORT_NO_SUBINDEX 0x06090011u
#define ABORT_VALUE_RANGE 0x06090030u
#define ABORT_VALUE_TOO_HIGH 0x06090031u
#define ABORT_VALUE_TOO_LOW 0x06090032u
#define ABORT_MAX_LESS_THAN_MIN 0x06090036u
#define ABORT_DEVICE_STATE 0x08000022u
#define ABORT_NO_DATA 0x08000024u

#define EMCY_SLOTS 9                     /* node n sends EMCYs in cycles k % 9 == n */
#define EMCY_MIN_INTERVAL_NS 100000000LL /* one per code per 0.1 s */
#define EMCY_IDLE_NS 5000000LL           /* 5 ms without a cycle: EMCYs go at once */
#define MAX_COMMAND_LEAD_CYCLES 2
#define MISSING_CYCLES_TO_FAULT 3        /* real time: COMMANDs without SENSORS */
#define INVALID_INPUT_CYCLES_TO_BRAKE 3
#define RESYNC_FRAMES 3
#define FIRST_SETPOINT_ALLOWANCE_RAD 5e-3
#define SETPOINT_SLACK_RAD (4.0 / 16777216.0)
#define SENSOR_POSITION_MARGIN_RAD 0.1
#define SENSOR_SPEED_FACTOR 2.0
#define SENSOR_NOISE_ALLOWANCE_RAD 1e-4
#define MIN_HEARTBEAT_PERIOD_MS 10
#define PENDING 4                        /* cycles a joint keeps waiting, either way */

/* ---- what the board knows of its drive (the config file) -------------------------- */
typedef struct {
    int axis;
    double stiffness_nm_per_rad, derivative_filter_s, period_s, gain_switch_time_constant_s;
    double friction_coulomb_nm, friction_torque_dependent, friction_viscous_nms_per_rad;
    double friction_velocity_band_rad_per_s;
    double motor_torque_rating_nm, max_velocity_rad_per_s;
    double position_min_rad, position_max_rad;        /* the hard limits */
    int realtime;                                     /* 0: lockstep */
    double timeout_s, command_grace_s, heartbeat_period_s;
} drive_t;

typedef struct {
    int used;
    uint16_t c16;
    unsigned char data[FRAME_SENSORS_LENGTH];
    long long at_ns;
} pending_sensors_t;

typedef struct {
    int used, refused;
    uint16_t c16;
    unsigned char data[FRAME_COMMAND_LENGTH];
} pending_command_t;

typedef struct {
    drive_t d;
    int robot, plant;                     /* sockets */
    /* dictionary */
    unsigned hb_ms;
    float staged[4];
    int staged_set[4];
    float staged_inertia[2];      /* 0x2002: scheduled gains' inertia interval, NaN: unset */
    int have_gains;
    float gains[4];
    uint8_t control_mode;
    float torque_limit_nm, pos_min_rad, pos_max_rad;
    uint32_t cycles, late_frames, missed_cycles, rejected_frames;
    uint8_t window[100];
    int window_n, window_at;
    /* law */
    jlq_params_t params, pending_params;
    int params_pending;
    jlq_state_t law;
    /* states */
    int state, nmt, started;
    long long next_heartbeat_ns;
    /* cycle */
    int have_cycle;
    uint32_t cycle_full;
    unsigned char last_sensors[FRAME_SENSORS_LENGTH];
    unsigned char last_command[FRAME_COMMAND_LENGTH];
    int have_last_command;
    uint32_t last_command_cycle;
    long long last_command_ns, last_sensors_ns;
    int have_last_command_ns, have_last_sensors_ns;
    int commands_since_sensors;
    pending_sensors_t sensors[PENDING];
    pending_command_t commands[PENDING];
    int have_held, have_target;
    double held_q2d, held_g, target_q2d, target_g;
    double held_q2d_dot, target_q2d_dot;      /* velocity feed-forward */
    uint32_t target_cycle;
    int have_reading;
    double reading_q1, reading_q2;
    uint32_t reading_cycle;
    int invalid_inputs;
    int refused_run, refused_count;
    uint16_t refused_c16;
    int answered;                          /* an answer went out for cycle_full */
    unsigned char answer_torque[FRAME_MOTOR_TORQUE_LENGTH], answer_status[FRAME_STATUS_LENGTH];
    /* EMCY */
    uint16_t emcy_codes[16];
    long long emcy_at[16];
    int emcy_known;
    unsigned char emcy_queue[8][8];
    int emcy_queued;
    uint32_t emcy_cycle_seen, emcy_sent_in_cycle;
    int emcy_have_cycle, emcy_sent_this_cycle;
    long long emcy_cycle_changed_ns;
} joint_t;

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int sig) { (void)sig; stop_requested = 1; }

static long long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* ---- little-endian fields ----------------------------------------------------------- */
static uint16_t get_u16(const unsigned char *p) { return (uint16_t)(p[0] | p[1] << 8); }
static int16_t get_i16(const unsigned char *p) { return (int16_t)get_u16(p); }
static uint32_t get_u32(const unsigned char *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static int32_t get_i32(const unsigned char *p) { return (int32_t)get_u32(p); }
static void put_u16(unsigned char *p, uint16_t v) { p[0] = (unsigned char)v; p[1] = (unsigned char)(v >> 8); }
static void put_u32(unsigned char *p, uint32_t v)
{
    p[0] = (unsigned char)v; p[1] = (unsigned char)(v >> 8);
    p[2] = (unsigned char)(v >> 16); p[3] = (unsigned char)(v >> 24);
}
static void put_i32(unsigned char *p, int32_t v) { put_u32(p, (uint32_t)v); }
static uint32_t float_bits(float f) { uint32_t u; memcpy(&u, &f, 4); return u; }
static float bits_float(uint32_t u) { float f; memcpy(&f, &u, 4); return f; }

/* signed distance of a 16-bit cycle from the full expected one (docs: cycle_delta) */
static int cycle_delta(uint16_t c16, uint32_t expected)
{
    int d = (int)((c16 - (expected & 0xFFFFu)) & 0xFFFFu);
    return d >= 32768 ? d - 65536 : d;
}

/* ---- sending ------------------------------------------------------------------------ */
static void send_frame(int sock, uint32_t id, const unsigned char *data, int len, int fd)
{
    if (fd) {
        struct canfd_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = id;
        f.len = (unsigned char)len;
        f.flags = CANFD_BRS;
        memcpy(f.data, data, (size_t)len);
        if (write(sock, &f, CANFD_MTU) != CANFD_MTU)
            fprintf(stderr, "c_joint: send 0x%03X: %s\n", (unsigned)id, strerror(errno));
    } else {
        struct can_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = id;
        f.can_dlc = (unsigned char)len;
        memcpy(f.data, data, (size_t)len);
        if (write(sock, &f, CAN_MTU) != CAN_MTU)
            fprintf(stderr, "c_joint: send 0x%03X: %s\n", (unsigned)id, strerror(errno));
    }
}

static void send_heartbeat(joint_t *j, unsigned char state)
{
    send_frame(j->robot, COB_HEARTBEAT + (uint32_t)j->d.axis, &state, 1, 0);
}

static void send_brake(joint_t *j, uint16_t c16)
{
    unsigned char mt[FRAME_MOTOR_TORQUE_LENGTH] = {0};
    put_u16(mt + FRAME_MOTOR_TORQUE_CYCLE16_OFFSET, c16);
    mt[FRAME_MOTOR_TORQUE_CONTROL_OFFSET] = 1;                    /* BRAKE */
    send_frame(j->plant, COB_MOTOR_TORQUE + (uint32_t)j->d.axis, mt, sizeof mt, 1);
}

/* ---- EMCY: one per code per 0.1 s, in this node's cycle slot ----------------------- */
static int current_cycle(const joint_t *j, uint32_t *cycle)
{
    *cycle = j->cycle_full;
    return j->have_cycle;
}

static void emcy_flush(joint_t *j, long long now)
{
    uint32_t cycle;
    int have = current_cycle(j, &cycle);
    if (j->emcy_queued == 0)
        return;
    if (have != j->emcy_have_cycle || cycle != j->emcy_cycle_seen) {
        j->emcy_have_cycle = have;
        j->emcy_cycle_seen = cycle;
        j->emcy_cycle_changed_ns = now;
    }
    if (!have || now - j->emcy_cycle_changed_ns >= EMCY_IDLE_NS) {
        for (int i = 0; i < j->emcy_queued; ++i)
            send_frame(j->robot, COB_EMCY + (uint32_t)j->d.axis, j->emcy_queue[i], 8, 0);
        j->emcy_queued = 0;
    } else if ((int)(cycle % EMCY_SLOTS) == j->d.axis
               && !(j->emcy_sent_this_cycle && j->emcy_sent_in_cycle == cycle)) {
        j->emcy_sent_this_cycle = 1;
        j->emcy_sent_in_cycle = cycle;
        send_frame(j->robot, COB_EMCY + (uint32_t)j->d.axis, j->emcy_queue[0], 8, 0);
        memmove(j->emcy_queue[0], j->emcy_queue[1], (size_t)(j->emcy_queued - 1) * 8);
        j->emcy_queued -= 1;
    }
}

static void emcy(joint_t *j, uint16_t code, uint16_t detail, long long now)
{
    int i;
    unsigned char f[8];
    for (i = 0; i < j->emcy_known && j->emcy_codes[i] != code; ++i) {
    }
    if (i < j->emcy_known && now - j->emcy_at[i] < EMCY_MIN_INTERVAL_NS)
        return;
    if (i == j->emcy_known && j->emcy_known < 16)
        j->emcy_codes[j->emcy_known++] = code;
    if (i < 16)
        j->emcy_at[i] = now;
    put_u16(f + FRAME_EMCY_ERROR_CODE_OFFSET, code);
    f[FRAME_EMCY_ERROR_REGISTER_OFFSET] = (unsigned char)(code == 0 ? 0 : (0x01 | ((code >> 12) == 8 ? 0x10 : 0)));
    f[FRAME_EMCY_NODE_STATE_OFFSET] = (unsigned char)j->state;
    put_u16(f + FRAME_EMCY_CYCLE16_OFFSET, (uint16_t)j->cycle_full);
    put_u16(f + FRAME_EMCY_DETAIL_OFFSET, detail);
    if (code == EMCY_PARAMETER_REFUSED) {            /* answers an SDO request: at once */
        send_frame(j->robot, COB_EMCY + (uint32_t)j->d.axis, f, 8, 0);
        return;
    }
    if (j->emcy_queued < 8)
        memcpy(j->emcy_queue[j->emcy_queued++], f, 8);
    emcy_flush(j, now);
}

/* ---- the law's parameters in the kernel's Q formats (joint_law.h) ------------------- */
static int to_fixed(double value, int frac, int32_t *raw)
{
    double scaled = value * ldexp(1.0, frac);
    double r;
    if (!isfinite(scaled))
        return -1;
    r = nearbyint(scaled);                    /* half to even */
    if (fabs(r) > 2147483647.0)
        return -1;                            /* does not fit the format */
    if (value != 0.0 && fabs(r * ldexp(1.0, -frac) - value) > 1e-3 * fabs(value))
        return -1;                            /* loses more than 0.1 % of its value */
    *raw = (int32_t)r;
    return 0;
}

static int law_params(const joint_t *j, const float gains[4], jlq_params_t *out)
{
    const drive_t *d = &j->d;
    double k = d->stiffness_nm_per_rad, kt = gains[2], ks = gains[3];
    double denominator = d->derivative_filter_s + d->period_s;
    int bad = 0;
    if (j->control_mode == 2)                 /* PD: K_T = K_S = 0 */
        kt = ks = 0.0;
    bad |= to_fixed(gains[0], 8, &out->kp);
    bad |= to_fixed(gains[1], 8, &out->kd);
    bad |= to_fixed(kt / k, 23, &out->kt_over_k);
    bad |= to_fixed(ks / k, 32, &out->ks_over_k);
    bad |= to_fixed(1.0 / k, 39, &out->compliance);
    bad |= to_fixed(j->torque_limit_nm, 16, &out->tau_max);
    bad |= to_fixed(d->friction_coulomb_nm, 16, &out->friction_coulomb);
    bad |= to_fixed(d->friction_torque_dependent, 30, &out->friction_mu);
    bad |= to_fixed(d->friction_viscous_nms_per_rad, 8, &out->friction_viscous);
    bad |= to_fixed(1.0 / d->friction_velocity_band_rad_per_s, 16, &out->friction_inv_band);
    bad |= to_fixed(d->derivative_filter_s / denominator, 30, &out->filter_a);
    bad |= to_fixed(1.0 / denominator, 16, &out->filter_b);
    bad |= to_fixed(d->gain_switch_time_constant_s > 0.0
                    ? exp(-d->period_s / d->gain_switch_time_constant_s) : 0.0, 30,
                    &out->switch_decay);
    return bad ? -1 : 0;
}

/* ---- states --------------------------------------------------------------------------- */
static int edge_allowed(int from, int to)
{
    switch (from) {
    case ST_PRE_OPERATIONAL: return to == ST_OPERATIONAL || to == ST_HOLD || to == ST_BRAKED || to == ST_STOPPED;
    case ST_OPERATIONAL: return to == ST_PRE_OPERATIONAL || to == ST_HOLD || to == ST_BRAKED || to == ST_STOPPED;
    case ST_HOLD: return to == ST_PRE_OPERATIONAL || to == ST_BRAKED || to == ST_STOPPED;
    case ST_BRAKED: return to == ST_PRE_OPERATIONAL || to == ST_STOPPED;
    case ST_STOPPED: return to == ST_PRE_OPERATIONAL;
    default: return 0;
    }
}

static int set_state(joint_t *j, int state)
{
    if (state == j->state)
        return 1;
    if (!edge_allowed(j->state, state))
        return 0;
    if (state != ST_OPERATIONAL && state != ST_HOLD)
        j->have_held = j->have_target = 0;   /* the next start checks against the arm */
    j->state = state;
    return 1;
}

static void enter_fault(joint_t *j, int state, uint16_t code, uint16_t detail, long long now)
{
    if (state != j->state && set_state(j, state))
        emcy(j, code, detail, now);
}

static void forget_cycle(joint_t *j)
{
    j->have_cycle = 0;
    j->have_reading = 0;
    memset(j->sensors, 0, sizeof j->sensors);
}

static void reset_parameters(joint_t *j)
{
    j->hb_ms = (unsigned)lround(j->d.heartbeat_period_s * 1e3);
    memset(j->staged_set, 0, sizeof j->staged_set);
    j->staged_inertia[0] = j->staged_inertia[1] = NAN;
    j->have_gains = 0;
    j->params_pending = 0;
    j->control_mode = 1;
    j->torque_limit_nm = (float)j->d.motor_torque_rating_nm;
    j->pos_min_rad = (float)j->d.position_min_rad;
    j->pos_max_rad = (float)j->d.position_max_rad;
}

static void enter_stopped(joint_t *j)
{
    set_state(j, ST_STOPPED);
    j->nmt = HB_STOPPED;
    j->started = 0;
    memset(j->commands, 0, sizeof j->commands);
    memset(j->sensors, 0, sizeof j->sensors);
    j->answered = 0;
    send_brake(j, (uint16_t)j->cycle_full);
    forget_cycle(j);
    send_heartbeat(j, HB_STOPPED);
}

/* ---- SDO server ------------------------------------------------------------------------ */
typedef struct { uint16_t index; uint8_t sub; uint8_t size; char access; } object_t;  /* 'r' 'w' 'b' */
static const object_t OBJECTS[] = {
    {0x1017, 0, 2, 'b'},
    {0x2000, 1, 4, 'b'}, {0x2000, 2, 4, 'b'}, {0x2000, 3, 4, 'b'}, {0x2000, 4, 4, 'b'},
    {0x2001, 0, 1, 'w'}, {0x2002, 1, 4, 'b'}, {0x2002, 2, 4, 'b'}, {0x2010, 0, 1, 'b'},
    {0x2020, 1, 4, 'b'}, {0x2020, 2, 4, 'b'}, {0x2020, 3, 4, 'b'},
    {0x2030, 1, 4, 'r'}, {0x2030, 2, 4, 'r'}, {0x2030, 3, 4, 'r'},
    {0x2031, 1, 4, 'r'}, {0x2031, 2, 4, 'r'}, {0x2031, 3, 4, 'r'}, {0x2031, 4, 4, 'r'},
    {0x2100, 1, 4, 'r'}, {0x2100, 2, 4, 'r'}, {0x2100, 3, 4, 'r'}, {0x2100, 4, 4, 'r'},
    {0x2100, 5, 1, 'r'},
};

static void sdo_reply(joint_t *j, uint8_t command, uint16_t index, uint8_t sub, uint32_t value)
{
    unsigned char f[8] = {0};
    f[0] = command;
    put_u16(f + 1, index);
    f[3] = sub;
    put_u32(f + 4, value);
    send_frame(j->robot, COB_SDO_RESPONSE + (uint32_t)j->d.axis, f, 8, 0);
}

static int success_percent(const joint_t *j)
{
    int on_time = 0;
    if (j->window_n == 0)
        return 0;
    for (int i = 0; i < j->window_n; ++i)
        on_time += j->window[i];
    return (int)lround(100.0 * on_time / j->window_n);
}

/* 0 and *value, or an abort code */
static uint32_t sdo_read(const joint_t *j, uint16_t index, uint8_t sub, uint32_t *value)
{
    const drive_t *d = &j->d;
    switch (index) {
    case 0x1017: *value = j->hb_ms; return 0;
    case 0x2000:
        if (j->have_gains) { *value = float_bits(j->gains[sub - 1]); return 0; }
        if (!j->staged_set[sub - 1]) return ABORT_NO_DATA;
        *value = float_bits(j->staged[sub - 1]);
        return 0;
    case 0x2002: *value = float_bits(j->staged_inertia[sub - 1]); return 0;
    case 0x2010: *value = j->control_mode; return 0;
    case 0x2020:
        *value = float_bits(sub == 1 ? j->torque_limit_nm : sub == 2 ? j->pos_min_rad : j->pos_max_rad);
        return 0;
    case 0x2030:
        if (sub == 3) { *value = (uint32_t)lround(d->period_s * 1e6); return 0; }
        *value = float_bits((float)(sub == 1 ? d->stiffness_nm_per_rad : d->derivative_filter_s));
        return 0;
    case 0x2031: {
        double v[] = {d->friction_coulomb_nm, d->friction_torque_dependent,
                      d->friction_viscous_nms_per_rad, d->friction_velocity_band_rad_per_s};
        *value = float_bits((float)v[sub - 1]);
        return 0;
    }
    case 0x2100: {
        uint32_t v[] = {j->cycles, j->late_frames, j->missed_cycles, j->rejected_frames,
                        (uint32_t)success_percent(j)};
        *value = v[sub - 1];
        return 0;
    }
    default: return ABORT_NO_OBJECT;
    }
}

static uint32_t commit_gains(joint_t *j, long long now)
{
    float gains[4];
    jlq_params_t params;
    for (int i = 0; i < 4; ++i) {
        if (!j->staged_set[i])
            return ABORT_DEVICE_STATE;     /* not all four written */
        gains[i] = j->staged[i];
    }
    if (law_params(j, gains, &params) != 0) {
        emcy(j, EMCY_PARAMETER_REFUSED, 1, now);
        return ABORT_VALUE_RANGE;
    }
    memcpy(j->gains, gains, sizeof gains);
    if (!j->have_gains) {
        j->params = params;
        jlq_reset(&j->law);
        j->have_gains = 1;
    } else {                                /* a running joint switches with the next COMMAND */
        j->pending_params = params;
        j->params_pending = 1;
    }
    return 0;
}

static uint32_t sdo_write(joint_t *j, uint16_t index, uint8_t sub, uint32_t raw, long long now)
{
    float f = bits_float(raw);
    int safety = index == 0x2010 || index == 0x2020;
    if (safety && j->nmt == HB_OPERATIONAL)
        return ABORT_DEVICE_STATE;
    switch (index) {
    case 0x1017:
        if (raw > 0 && raw < MIN_HEARTBEAT_PERIOD_MS)
            return ABORT_VALUE_TOO_LOW;
        j->hb_ms = raw;
        return 0;
    case 0x2000:
        if (!isfinite(f))
            return ABORT_VALUE_RANGE;
        j->staged[sub - 1] = f;
        j->staged_set[sub - 1] = 1;
        return 0;
    case 0x2001:
        /* the interval is for a stability check this board does not make: forgotten */
        j->staged_inertia[0] = j->staged_inertia[1] = NAN;
        return raw == 1 ? commit_gains(j, now) : ABORT_VALUE_RANGE;
    case 0x2002:
        if (!isfinite(f) || f <= 0.0f)
            return ABORT_VALUE_RANGE;
        j->staged_inertia[sub - 1] = f;
        return 0;
    case 0x2010:
        if (raw != 1 && raw != 2)
            return ABORT_VALUE_RANGE;
        j->control_mode = (uint8_t)raw;
        return 0;
    case 0x2020:
        if (sub == 1) {
            float before = j->torque_limit_nm;
            if (!isfinite(f))
                return ABORT_VALUE_RANGE;
            if (f > j->d.motor_torque_rating_nm)
                return ABORT_VALUE_TOO_HIGH;
            if (f <= 0.0f)
                return ABORT_VALUE_TOO_LOW;
            j->torque_limit_nm = f;
            if (j->have_gains && law_params(j, j->gains, &j->params) != 0) {
                j->torque_limit_nm = before;
                law_params(j, j->gains, &j->params);
                return ABORT_VALUE_RANGE;
            }
            return 0;
        }
        if (!(f >= j->d.position_min_rad - 1e-6 && f <= j->d.position_max_rad + 1e-6))
            return ABORT_VALUE_RANGE;
        if (sub == 2) {
            if (f >= j->pos_max_rad)
                return ABORT_MAX_LESS_THAN_MIN;
            j->pos_min_rad = f;
        } else {
            if (f <= j->pos_min_rad)
                return ABORT_MAX_LESS_THAN_MIN;
            j->pos_max_rad = f;
        }
        return 0;
    default:
        return ABORT_NO_OBJECT;
    }
}

static void on_sdo(joint_t *j, const unsigned char *data, int len, long long now)
{
    uint8_t command, sub;
    uint16_t index;
    const object_t *obj = NULL;
    int known_index = 0;
    uint32_t abort_code, value = 0;
    if (j->state == ST_STOPPED)
        return;                             /* CiA 301: only NMT is served */
    if (len != 8) {
        j->rejected_frames++;
        return;
    }
    command = data[0];
    index = get_u16(data + 1);
    sub = data[3];
    for (size_t i = 0; i < sizeof OBJECTS / sizeof OBJECTS[0]; ++i) {
        if (OBJECTS[i].index == index) {
            known_index = 1;
            if (OBJECTS[i].sub == sub)
                obj = &OBJECTS[i];
        }
    }
    if (command != 0x40 && command != 0x23 && command != 0x2B && command != 0x2F) {
        sdo_reply(j, 0x80, index, sub, ABORT_COMMAND_INVALID);
        return;
    }
    if (obj == NULL) {
        sdo_reply(j, 0x80, index, sub, known_index ? ABORT_NO_SUBINDEX : ABORT_NO_OBJECT);
        return;
    }
    if (command == 0x40) {
        if (obj->access == 'w') {
            sdo_reply(j, 0x80, index, sub, ABORT_WRITE_ONLY);
            return;
        }
        abort_code = sdo_read(j, index, sub, &value);
        if (abort_code)
            sdo_reply(j, 0x80, index, sub, abort_code);
        else
            sdo_reply(j, obj->size == 4 ? 0x43 : obj->size == 2 ? 0x4B : 0x4F, index, sub, value);
        return;
    }
    if (obj->access == 'r') {
        sdo_reply(j, 0x80, index, sub, ABORT_READ_ONLY);
        return;
    }
    if ((command == 0x23 ? 4 : command == 0x2B ? 2 : 1) != obj->size) {
        sdo_reply(j, 0x80, index, sub, ABORT_LENGTH_MISMATCH);
        return;
    }
    value = get_u32(data + 4);
    if (obj->size == 2)
        value &= 0xFFFFu;
    else if (obj->size == 1)
        value &= 0xFFu;
    abort_code = sdo_write(j, index, sub, value, now);
    sdo_reply(j, abort_code ? 0x80 : 0x60, index, sub, abort_code);
}

/* ---- NMT ------------------------------------------------------------------------------- */
static void on_nmt(joint_t *j, const unsigned char *data, int len, long long now)
{
    if (len != FRAME_NMT_LENGTH) {
        j->rejected_frames++;
        return;
    }
    if (data[FRAME_NMT_NODE_ID_OFFSET] != 0 && data[FRAME_NMT_NODE_ID_OFFSET] != j->d.axis)
        return;
    switch (data[FRAME_NMT_COMMAND_OFFSET]) {
    case NMT_START:
        if (!j->have_gains) {
            emcy(j, EMCY_PARAMETER_REFUSED, 0xFFFF, now);
            return;
        }
        if (j->state == ST_STOPPED)
            set_state(j, ST_PRE_OPERATIONAL);   /* braked until a TRACK COMMAND */
        if (!j->started) {
            forget_cycle(j);                     /* the master starts its cycles afresh */
            memset(j->commands, 0, sizeof j->commands);
        }
        j->started = 1;
        j->nmt = HB_OPERATIONAL;
        break;
    case NMT_STOP:
        enter_stopped(j);
        break;
    case NMT_GO_PRE_OPERATIONAL:
    case NMT_RESET_NODE:
        if (data[0] == NMT_GO_PRE_OPERATIONAL && j->state == ST_STOPPED)
            return;                              /* a stop is final */
        j->started = 0;
        set_state(j, ST_PRE_OPERATIONAL);
        j->nmt = HB_PRE_OPERATIONAL;
        if (data[0] == NMT_RESET_NODE) {
            reset_parameters(j);
            memset(j->commands, 0, sizeof j->commands);
            memset(j->sensors, 0, sizeof j->sensors);
            send_heartbeat(j, HB_BOOT_UP);
        }
        break;
    default:
        j->rejected_frames++;
    }
}

/* ---- the cycle ------------------------------------------------------------------------- */
static pending_sensors_t *find_sensors(joint_t *j, uint16_t c16)
{
    for (int i = 0; i < PENDING; ++i)
        if (j->sensors[i].used && j->sensors[i].c16 == c16)
            return &j->sensors[i];
    return NULL;
}

static pending_command_t *find_command(joint_t *j, uint16_t c16)
{
    for (int i = 0; i < PENDING; ++i)
        if (j->commands[i].used && j->commands[i].c16 == c16)
            return &j->commands[i];
    return NULL;
}

static double max_step_rad(const joint_t *j) { return j->d.max_velocity_rad_per_s * j->d.period_s; }

static void track_from(joint_t *j)
{
    double step = max_step_rad(j);
    if (fabs(j->target_q2d - j->held_q2d) <= step) {
        j->held_q2d = j->target_q2d;
    } else {
        j->held_q2d = j->held_q2d + copysign(step, j->target_q2d - j->held_q2d);
    }
    j->held_g = j->target_g;
    j->held_q2d_dot = j->target_q2d_dot;
}

static void catch_up(joint_t *j)
{
    if (j->have_held && j->have_target)
        track_from(j);
}

static int accept_setpoint(joint_t *j, double q2d, double q2d_dot, double q2_meas, long long now)
{
    int reachable;
    if (!(q2d >= j->pos_min_rad && q2d <= j->pos_max_rad)
        || fabs(q2d_dot) > j->d.max_velocity_rad_per_s) {
        j->rejected_frames++;
        emcy(j, EMCY_SETPOINT_OUT_OF_RANGE, (uint16_t)j->d.axis, now);
        return 0;
    }
    if (j->have_target) {
        double cycles = (double)(j->cycle_full - j->target_cycle);
        if (cycles < 1)
            cycles = 1;
        reachable = fabs(q2d - j->target_q2d) <= cycles * max_step_rad(j) + SETPOINT_SLACK_RAD;
    } else {
        reachable = fabs(q2d - q2_meas) <= max_step_rad(j) + FIRST_SETPOINT_ALLOWANCE_RAD;
    }
    if (!reachable) {
        j->rejected_frames++;
        emcy(j, EMCY_SETPOINT_JUMP, (uint16_t)j->d.axis, now);
    }
    return reachable;
}

static void track(joint_t *j, double q2d, double g, double q2d_dot)
{
    j->target_q2d = q2d;
    j->target_g = g;
    j->target_q2d_dot = q2d_dot;
    j->target_cycle = j->cycle_full;
    j->have_target = 1;
    if (!j->have_held) {
        j->held_q2d = q2d;
        j->held_g = g;
        j->held_q2d_dot = q2d_dot;
        j->have_held = 1;
    } else {
        track_from(j);
    }
}

static void follow(joint_t *j, const unsigned char *command, double q2_meas, long long now)
{
    int a = j->d.axis - 1;
    int mode = command[FRAME_COMMAND_MODE_OFFSET];
    double q2d = get_i32(command + FRAME_COMMAND_Q2D_1_OFFSET + COMMAND_AXIS_BYTES * a)
                 / (double)FRAME_COMMAND_Q2D_1_COUNTS_PER_RAD;
    double g = get_i16(command + FRAME_COMMAND_GRAVITY_1_OFFSET + COMMAND_AXIS_BYTES * a)
               / (double)FRAME_COMMAND_GRAVITY_1_COUNTS_PER_NM;
    double q2d_dot = get_i16(command + FRAME_COMMAND_Q2D_DOT_1_OFFSET + COMMAND_AXIS_BYTES * a)
                     / (double)FRAME_COMMAND_Q2D_DOT_1_COUNTS_PER_RAD_PER_S;
    if (!(command[FRAME_COMMAND_ENABLE_MASK_OFFSET] & (1u << a))) {
        set_state(j, ST_PRE_OPERATIONAL);
        return;
    }
    if (mode == MODE_TRACK && (j->state == ST_PRE_OPERATIONAL || j->state == ST_OPERATIONAL)) {
        if (accept_setpoint(j, q2d, q2d_dot, q2_meas, now)) {
            if (j->state == ST_PRE_OPERATIONAL)
                jlq_reset(&j->law);            /* fresh filters after the brake */
            set_state(j, ST_OPERATIONAL);
            track(j, q2d, g, q2d_dot);
        } else if (j->state == ST_OPERATIONAL) {
            catch_up(j);
        }
    } else if (mode == MODE_HOLD) {
        if (!j->have_held && accept_setpoint(j, q2d, 0.0, q2_meas, now))
            track(j, q2d, g, 0.0);
        if (j->have_held)
            set_state(j, ST_HOLD);
    }
}

/* Which readings the law may not use: the wire's invalid or saturation values,
 * positions beyond the hard stops (plus margin) or further from the last reading
 * than the axis can move since. */
static int implausible(int32_t raw) { return raw == INT32_MIN || raw == INT32_MAX || raw == -INT32_MAX; }

static uint8_t refused_readings(joint_t *j, const unsigned char *s, double *q2_out, long long now)
{
    int32_t q1r = get_i32(s + FRAME_SENSORS_Q1_OFFSET), q2r = get_i32(s + FRAME_SENSORS_Q2_OFFSET);
    int32_t taur = get_i32(s + FRAME_SENSORS_TAU_OFFSET);
    double q1 = q1r / (double)FRAME_SENSORS_Q1_COUNTS_PER_RAD, q2 = q2r / (double)FRAME_SENSORS_Q2_COUNTS_PER_RAD;
    double lo = j->d.position_min_rad - SENSOR_POSITION_MARGIN_RAD;
    double hi = j->d.position_max_rad + SENSOR_POSITION_MARGIN_RAD;
    double reach = -1.0;
    uint8_t refused = 0;
    if (j->have_reading) {
        double cycles = (double)(j->cycle_full - j->reading_cycle);
        if (cycles < 1)
            cycles = 1;
        reach = cycles * SENSOR_SPEED_FACTOR * max_step_rad(j) + SENSOR_NOISE_ALLOWANCE_RAD;
    }
    if (!(q1 >= lo && q1 <= hi) || implausible(q1r) || (reach >= 0 && fabs(q1 - j->reading_q1) > reach))
        refused |= JLW_REFUSED_Q1;
    if (!(q2 >= lo && q2 <= hi) || implausible(q2r) || (reach >= 0 && fabs(q2 - j->reading_q2) > reach))
        refused |= JLW_REFUSED_Q2;
    if (!refused) {
        j->have_reading = 1;
        j->reading_q1 = q1;
        j->reading_q2 = q2;
        j->reading_cycle = j->cycle_full;
    }
    if (implausible(taur))
        refused |= JLW_REFUSED_TAU;
    if (refused) {
        j->rejected_frames++;
        emcy(j, EMCY_FRAME_RANGE, (uint16_t)(COB_SENSORS + j->d.axis), now);
    }
    *q2_out = (refused & JLW_REFUSED_Q2) ? NAN : q2;
    return refused;
}

static void window_record(joint_t *j, int on_time)
{
    j->window[j->window_at] = (uint8_t)(on_time != 0);
    j->window_at = (j->window_at + 1) % 100;
    if (j->window_n < 100)
        j->window_n++;
}

static void send_answers(joint_t *j, const unsigned char *mt, const unsigned char *st)
{
    memcpy(j->answer_torque, mt, sizeof j->answer_torque);
    memcpy(j->answer_status, st, sizeof j->answer_status);
    j->answered = 1;
    send_frame(j->plant, COB_MOTOR_TORQUE + (uint32_t)j->d.axis, mt, FRAME_MOTOR_TORQUE_LENGTH, 1);
    send_frame(j->robot, COB_STATUS + (uint32_t)j->d.axis, st, FRAME_STATUS_LENGTH, 1);
}

/* the answers of a cycle without the law: braked, STATUS with the readings */
static void send_braked_answers(joint_t *j, const unsigned char *s, uint8_t refused, uint8_t flags)
{
    unsigned char mt[FRAME_MOTOR_TORQUE_LENGTH] = {0}, st[FRAME_STATUS_LENGTH] = {0};
    int32_t q2r = get_i32(s + FRAME_SENSORS_Q2_OFFSET), taur = get_i32(s + FRAME_SENSORS_TAU_OFFSET);
    put_u16(mt + FRAME_MOTOR_TORQUE_CYCLE16_OFFSET, (uint16_t)j->cycle_full);
    mt[FRAME_MOTOR_TORQUE_FLAGS_OFFSET] = flags;
    mt[FRAME_MOTOR_TORQUE_CONTROL_OFFSET] = 1;
    put_u16(st + FRAME_STATUS_CYCLE16_OFFSET, (uint16_t)j->cycle_full);
    st[FRAME_STATUS_STATE_OFFSET] = (unsigned char)j->state;
    st[FRAME_STATUS_FLAGS_OFFSET] = flags;
    put_i32(st + FRAME_STATUS_Q2_OFFSET, (refused & JLW_REFUSED_Q2) ? FRAME_STATUS_Q2_INVALID : q2r);
    put_u16(st + FRAME_STATUS_TAU_OFFSET, (uint16_t)((refused & JLW_REFUSED_TAU)
                                                      ? FRAME_STATUS_TAU_INVALID : jlw_status_torque(taur)));
    send_answers(j, mt, st);
}

/* quantize a set-point to its Q format, as the host does for the kernel's inputs */
static int32_t quantize(double value, int frac, uint32_t *clipped)
{
    double scaled = value * ldexp(1.0, frac);
    if (!isfinite(scaled))
        return INT32_MIN;
    if (scaled > 2147483647.0) { *clipped = JL_FLAG_INPUT_CLIPPED; return INT32_MAX; }
    if (scaled < -2147483647.0) { *clipped = JL_FLAG_INPUT_CLIPPED; return -INT32_MAX; }
    return (int32_t)nearbyint(scaled);
}

static void run_cycle(joint_t *j, pending_sensors_t *ps, pending_command_t *pc, int on_time, long long now)
{
    unsigned char s[FRAME_SENSORS_LENGTH], cmd[FRAME_COMMAND_LENGTH];
    uint16_t c16 = ps->c16;
    int have_cmd = pc != NULL && !pc->refused;
    uint8_t refused;
    double q2_meas;
    memcpy(s, ps->data, sizeof s);
    ps->used = 0;
    if (pc != NULL) {
        memcpy(cmd, pc->data, sizeof cmd);
        pc->used = 0;
    }
    if (j->have_cycle) {
        int d = cycle_delta(c16, j->cycle_full);
        if (d > 1)
            j->missed_cycles += (uint32_t)(d - 1);
        j->cycle_full += (uint32_t)d;
    } else {
        j->cycle_full = c16;
        j->have_cycle = 1;
    }
    memcpy(j->last_sensors, s, sizeof s);
    for (int i = 0; i < PENDING; ++i) {     /* what is for cycles passed can never be used */
        if (j->commands[i].used && cycle_delta(j->commands[i].c16, j->cycle_full) < 0)
            j->commands[i].used = 0;
        if (j->sensors[i].used) {
            int d = cycle_delta(j->sensors[i].c16, j->cycle_full);
            if (d <= 0 || (!j->d.realtime && d > 1))
                j->sensors[i].used = 0;
        }
    }
    refused = refused_readings(j, s, &q2_meas, now);
    if (have_cmd && j->started && j->have_gains
        && (j->state == ST_PRE_OPERATIONAL || j->state == ST_OPERATIONAL || j->state == ST_HOLD))
        follow(j, cmd, q2_meas, now);
    else if (j->state == ST_OPERATIONAL)
        catch_up(j);
    if (have_cmd) {
        memcpy(j->last_command, cmd, sizeof cmd);
        j->have_last_command = 1;
        j->last_command_cycle = j->cycle_full;
    }
    j->cycles++;
    {
        int running = (j->state == ST_OPERATIONAL || j->state == ST_HOLD) && j->have_held && j->have_gains;
        unsigned char mt[FRAME_MOTOR_TORQUE_LENGTH], st[FRAME_STATUS_LENGTH];
        jlw_cycle_t c;
        jlq_output_t out;
        uint32_t clipped = 0;
        int state_before;
        window_record(j, on_time && running);
        if (!running) {
            send_braked_answers(j, s, refused, 0);
            return;
        }
        c.cycle16 = (uint16_t)j->cycle_full;
        c.state = (uint8_t)j->state;
        c.refused = refused;
        c.q2d = quantize(j->held_q2d, 24, &clipped);
        c.g = quantize(j->held_g, 16, &clipped);
        /* holding: a set-point that stands still */
        c.q2d_dot = quantize(j->state == ST_OPERATIONAL ? j->held_q2d_dot : 0.0, 20, &clipped);
        c.host_flags = clipped;
        jlw_step(&j->params, &j->law, s, &c, mt, st, &out);
        state_before = j->state;
        if (out.flags & JL_FLAG_INVALID_INPUT) {
            if (++j->invalid_inputs >= INVALID_INPUT_CYCLES_TO_BRAKE)
                enter_fault(j, ST_BRAKED, EMCY_INVALID_SENSOR_INPUT, (uint16_t)j->d.axis, now);
        } else {
            j->invalid_inputs = 0;
        }
        if (j->state != state_before) {        /* this cycle braked the joint */
            send_braked_answers(j, s, refused, (uint8_t)out.flags);
            return;
        }
        send_answers(j, mt, st);
    }
}

static int resync(joint_t *j, uint16_t c16)
{
    j->refused_count = (j->refused_run && (uint16_t)(j->refused_c16 + 1) == c16) ? j->refused_count + 1 : 1;
    j->refused_run = 1;
    j->refused_c16 = c16;
    if (j->refused_count < RESYNC_FRAMES)
        return 0;
    memset(j->sensors, 0, sizeof j->sensors);
    forget_cycle(j);                          /* this frame starts the count again */
    j->refused_run = 0;
    return 1;
}

static void on_sensors(joint_t *j, const unsigned char *data, int len, long long now)
{
    uint16_t c16;
    pending_sensors_t *ps;
    if (len != FRAME_SENSORS_LENGTH || (data[FRAME_SENSORS_STATUS_OFFSET] & ~0x03u)) {
        j->rejected_frames++;                  /* malformed: counted */
        return;
    }
    c16 = get_u16(data + FRAME_SENSORS_CYCLE16_OFFSET);
    if (j->state == ST_STOPPED) {
        send_brake(j, c16);                   /* keep the brake engaged */
        return;
    }
    if (j->have_cycle) {
        int d = cycle_delta(c16, j->cycle_full);
        int conflict = 0, refuse = 0, duplicate = 0;
        if (d == 0) {
            duplicate = memcmp(data, j->last_sensors, FRAME_SENSORS_LENGTH) == 0;
            conflict = !duplicate;
        } else if (d < 0) {
            refuse = 1;
        } else if (!j->d.realtime) {
            refuse = d > 1;
        } else {
            long long period = (long long)llround(j->d.period_s * 1e9);
            refuse = d > 1 + (now - j->last_sensors_ns + period / 2) / period;
        }
        if (duplicate) {
            j->rejected_frames++;
            return;
        }
        if (conflict) {
            j->rejected_frames++;
            emcy(j, EMCY_FRAME_CONFLICT, (uint16_t)(COB_SENSORS + j->d.axis), now);
            if (j->answered) {                /* answer it again: the first may have gone early */
                send_frame(j->plant, COB_MOTOR_TORQUE + (uint32_t)j->d.axis, j->answer_torque, FRAME_MOTOR_TORQUE_LENGTH, 1);
                send_frame(j->robot, COB_STATUS + (uint32_t)j->d.axis, j->answer_status, FRAME_STATUS_LENGTH, 1);
            }
            return;
        }
        if (refuse && !resync(j, c16)) {
            j->rejected_frames++;
            emcy(j, EMCY_FRAME_STALE, (uint16_t)(COB_SENSORS + j->d.axis), now);
            return;
        }
    }
    ps = find_sensors(j, c16);
    if (ps != NULL) {
        j->rejected_frames++;
        if (memcmp(ps->data, data, FRAME_SENSORS_LENGTH) != 0)
            emcy(j, EMCY_FRAME_CONFLICT, (uint16_t)(COB_SENSORS + j->d.axis), now);
        return;
    }
    j->refused_run = 0;
    j->last_sensors_ns = now;
    j->have_last_sensors_ns = 1;
    j->commands_since_sensors = 0;
    for (int i = 0; i < PENDING && ps == NULL; ++i)
        if (!j->sensors[i].used)
            ps = &j->sensors[i];
    if (ps == NULL) {                         /* bounded: drop the oldest */
        ps = &j->sensors[0];
        for (int i = 1; i < PENDING; ++i)
            if (j->sensors[i].at_ns < ps->at_ns)
                ps = &j->sensors[i];
    }
    ps->used = 1;
    ps->c16 = c16;
    ps->at_ns = now;
    memcpy(ps->data, data, FRAME_SENSORS_LENGTH);
    if (find_command(j, c16) != NULL || !j->have_gains)
        run_cycle(j, ps, find_command(j, c16), 1, now);
}

static void on_command(joint_t *j, const unsigned char *data, int len, long long now)
{
    uint16_t c16;
    pending_command_t *pc;
    pending_sensors_t *ps;
    int a, invalid;
    if (j->state == ST_STOPPED)
        return;                               /* CiA 301 stopped: no process data */
    if (len != FRAME_COMMAND_LENGTH) {
        j->rejected_frames++;
        emcy(j, EMCY_FRAME_LENGTH, COB_COMMAND, now);
        return;
    }
    invalid = (data[FRAME_COMMAND_MODE_OFFSET] != MODE_TRACK && data[FRAME_COMMAND_MODE_OFFSET] != MODE_HOLD)
              || (data[FRAME_COMMAND_ENABLE_MASK_OFFSET] & 0x80);
    for (a = 0; a < 7; ++a)                   /* a set-point never carries the invalid marker */
        invalid |= get_i32(data + FRAME_COMMAND_Q2D_1_OFFSET + COMMAND_AXIS_BYTES * a) == INT32_MIN
                   || get_i16(data + FRAME_COMMAND_GRAVITY_1_OFFSET + COMMAND_AXIS_BYTES * a) == INT16_MIN
                   || get_i16(data + FRAME_COMMAND_Q2D_DOT_1_OFFSET + COMMAND_AXIS_BYTES * a) == INT16_MIN;
    if (invalid) {
        j->rejected_frames++;
        emcy(j, EMCY_FRAME_RANGE, (uint16_t)j->d.axis, now);
        return;
    }
    c16 = get_u16(data + FRAME_COMMAND_CYCLE16_OFFSET);
    if (j->have_cycle) {
        int d = cycle_delta(c16, j->cycle_full);
        long long period = (long long)llround(j->d.period_s * 1e9);
        long long silent = j->have_last_sensors_ns && now > j->last_sensors_ns
                           ? (now - j->last_sensors_ns) / period : 0;
        if (d == 0 && find_sensors(j, c16) == NULL && j->have_last_command
            && j->last_command_cycle == j->cycle_full
            && memcmp(data, j->last_command, FRAME_COMMAND_LENGTH) != 0) {
            j->rejected_frames++;             /* a second sender for the cycle just run */
            emcy(j, EMCY_FRAME_CONFLICT, COB_COMMAND, now);
            return;
        }
        if (d < 0 || (d == 0 && find_sensors(j, c16) == NULL)) {
            j->rejected_frames++;             /* duplicate or stale */
            return;
        }
        if (d > MAX_COMMAND_LEAD_CYCLES + silent) {
            j->rejected_frames++;
            emcy(j, EMCY_FRAME_STALE, COB_COMMAND, now);
            return;
        }
    }
    pc = find_command(j, c16);
    if (pc != NULL) {
        j->rejected_frames++;
        if (!pc->refused && memcmp(pc->data, data, FRAME_COMMAND_LENGTH) != 0) {
            pc->refused = 1;                  /* two set-points for one cycle: trust neither */
            emcy(j, EMCY_FRAME_CONFLICT, COB_COMMAND, now);
        }
    } else {
        if (j->params_pending) {              /* committed gains take effect from here */
            jlq_switch_gains(&j->params, &j->pending_params, &j->law);   /* bumpless */
            j->params = j->pending_params;
            j->params_pending = 0;
        }
        for (int i = 0; i < PENDING && pc == NULL; ++i)
            if (!j->commands[i].used)
                pc = &j->commands[i];
        if (pc == NULL) {
            pc = &j->commands[0];
            for (int i = 1; i < PENDING; ++i)
                if (cycle_delta(j->commands[i].c16, pc->c16) < 0)
                    pc = &j->commands[i];
        }
        pc->used = 1;
        pc->refused = 0;
        pc->c16 = c16;
        memcpy(pc->data, data, FRAME_COMMAND_LENGTH);
        j->last_command_ns = now;
        j->have_last_command_ns = 1;
        if (j->d.realtime && ++j->commands_since_sensors > MISSING_CYCLES_TO_FAULT
            && (j->state == ST_OPERATIONAL || j->state == ST_HOLD)) {
            enter_fault(j, ST_BRAKED, EMCY_COMMUNICATION_TIMEOUT, PLANT_NODE, now);
            send_brake(j, (uint16_t)j->cycle_full);
        }
    }
    ps = find_sensors(j, c16);
    if (ps != NULL)
        run_cycle(j, ps, find_command(j, c16), 1, now);
}

/* ---- time ------------------------------------------------------------------------------- */
static long long wait_ns(const joint_t *j)
{
    return j->d.realtime ? (long long)(j->d.command_grace_s * 1e9) : (long long)(j->d.timeout_s * 1e9) / 2;
}

static long long silence_ns(const joint_t *j)
{
    return (long long)((j->d.realtime ? 1 : 2) * j->d.timeout_s * 1e9);
}

static int master_outlived_plant(const joint_t *j)
{
    return j->have_last_command_ns && j->have_last_sensors_ns
           && j->last_command_ns - j->last_sensors_ns > silence_ns(j) / 4;
}

static long long next_deadline(const joint_t *j)
{
    long long best = j->next_heartbeat_ns;
    if (j->emcy_queued > 0 && j->emcy_cycle_changed_ns + EMCY_IDLE_NS < best)
        best = j->emcy_cycle_changed_ns + EMCY_IDLE_NS;   /* no cycle since: they go at once */
    for (int i = 0; i < PENDING; ++i)
        if (j->sensors[i].used && j->sensors[i].at_ns + wait_ns(j) < best)
            best = j->sensors[i].at_ns + wait_ns(j);
    if ((j->state == ST_OPERATIONAL || j->state == ST_HOLD) && j->have_last_command_ns) {
        if (j->state == ST_OPERATIONAL && j->last_command_ns + silence_ns(j) < best)
            best = j->last_command_ns + silence_ns(j);
        if (j->have_last_sensors_ns && master_outlived_plant(j) && j->last_sensors_ns + silence_ns(j) < best)
            best = j->last_sensors_ns + silence_ns(j);
    }
    return best;
}

static void on_timer(joint_t *j, long long now)
{
    pending_sensors_t *due = NULL;
    if (j->hb_ms > 0 && now >= j->next_heartbeat_ns) {
        send_heartbeat(j, (unsigned char)j->nmt);
        j->next_heartbeat_ns = now + (long long)j->hb_ms * 1000000LL;
    } else if (j->hb_ms == 0) {
        j->next_heartbeat_ns = now + 1000000000LL;
    }
    for (int i = 0; i < PENDING; ++i) {
        pending_sensors_t *ps = &j->sensors[i];
        if (ps->used && now >= ps->at_ns + wait_ns(j)
            && (due == NULL || (j->have_cycle ? cycle_delta(ps->c16, j->cycle_full) < cycle_delta(due->c16, j->cycle_full)
                                              : ps->at_ns < due->at_ns)))
            due = ps;
    }
    if (due != NULL) {                        /* COMMAND(k) did not come: the held set-point */
        j->late_frames++;
        run_cycle(j, due, NULL, 0, now);
    }
    if ((j->state == ST_OPERATIONAL || j->state == ST_HOLD) && j->have_last_command_ns) {
        int commands_silent = now - j->last_command_ns >= silence_ns(j);
        int sensors_silent = j->have_last_sensors_ns && now - j->last_sensors_ns >= silence_ns(j);
        if (sensors_silent && master_outlived_plant(j)) {
            enter_fault(j, ST_BRAKED, EMCY_COMMUNICATION_TIMEOUT, PLANT_NODE, now);
            send_brake(j, (uint16_t)j->cycle_full);
        } else if (commands_silent && j->state == ST_OPERATIONAL) {
            enter_fault(j, ST_HOLD, EMCY_COMMUNICATION_TIMEOUT, CONTROLLER_NODE, now);
        }
    }
    emcy_flush(j, now);
}

/* ---- sockets and the config file ------------------------------------------------------ */
static int open_can(const char *ifname, const struct can_filter *filters, int n)
{
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW), on = 1;
    struct ifreq ifr;
    struct sockaddr_can addr;
    if (s < 0) {
        fprintf(stderr, "error: cannot open a CAN socket: %s\n", strerror(errno));
        exit(2);
    }
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) != 0) {
        fprintf(stderr, "error: %s: no CAN FD (%s); expected an interface with mtu 72\n", ifname, strerror(errno));
        exit(2);
    }
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, filters, (socklen_t)(n * (int)sizeof *filters));
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "%s", ifname);
    if (ioctl(s, SIOCGIFINDEX, &ifr) != 0) {
        fprintf(stderr, "error: CAN interface %s: %s; expected one that is up (ip link)\n", ifname, strerror(errno));
        exit(2);
    }
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) != 0) {
        fprintf(stderr, "error: bind %s: %s\n", ifname, strerror(errno));
        exit(2);
    }
    return s;
}

typedef struct { const char *key; double *value; } key_t_;

static void read_config(const char *path, drive_t *d)
{
    FILE *f = fopen(path, "r");
    char line[256];
    int lineno = 0;
    double axis = 0, realtime = 0;
    key_t_ keys[] = {
        {"axis", &axis}, {"stiffness_nm_per_rad", &d->stiffness_nm_per_rad},
        {"derivative_filter_s", &d->derivative_filter_s}, {"period_s", &d->period_s},
        {"gain_switch_time_constant_s", &d->gain_switch_time_constant_s},
        {"friction_coulomb_nm", &d->friction_coulomb_nm},
        {"friction_torque_dependent", &d->friction_torque_dependent},
        {"friction_viscous_nms_per_rad", &d->friction_viscous_nms_per_rad},
        {"friction_velocity_band_rad_per_s", &d->friction_velocity_band_rad_per_s},
        {"motor_torque_rating_nm", &d->motor_torque_rating_nm},
        {"max_velocity_rad_per_s", &d->max_velocity_rad_per_s},
        {"position_min_rad", &d->position_min_rad}, {"position_max_rad", &d->position_max_rad},
        {"realtime", &realtime}, {"timeout_s", &d->timeout_s},
        {"command_grace_s", &d->command_grace_s}, {"heartbeat_period_s", &d->heartbeat_period_s},
    };
    int seen[sizeof keys / sizeof keys[0]] = {0};
    if (f == NULL) {
        fprintf(stderr, "error: --config %s: %s\n", path, strerror(errno));
        exit(2);
    }
    while (fgets(line, sizeof line, f) != NULL) {
        char key[64];
        double value;
        size_t i;
        ++lineno;
        if (line[0] == '#' || line[strspn(line, " \t\r\n")] == '\0')
            continue;
        if (sscanf(line, " %63[a-z_] = %lf", key, &value) != 2) {
            fprintf(stderr, "error: %s:%d: expected 'key = number', got %s", path, lineno, line);
            exit(2);
        }
        for (i = 0; i < sizeof keys / sizeof keys[0] && strcmp(keys[i].key, key) != 0; ++i) {
        }
        if (i == sizeof keys / sizeof keys[0]) {
            fprintf(stderr, "error: %s:%d: unknown key %s\n", path, lineno, key);
            exit(2);
        }
        *keys[i].value = value;
        seen[i] = 1;
    }
    fclose(f);
    for (size_t i = 0; i < sizeof keys / sizeof keys[0]; ++i) {
        if (!seen[i]) {
            fprintf(stderr, "error: %s: %s is missing\n", path, keys[i].key);
            exit(2);
        }
    }
    d->axis = (int)axis;
    d->realtime = realtime != 0;
    if (d->axis < 1 || d->axis > 7 || !(d->stiffness_nm_per_rad > 0) || !(d->period_s > 0)
        || !(d->friction_velocity_band_rad_per_s > 0) || !(d->timeout_s > 0)) {
        fprintf(stderr, "error: %s: axis must be 1..7, stiffness, period, velocity band and timeout > 0\n", path);
        exit(2);
    }
}

int main(int argc, char **argv)
{
    static joint_t j;
    const char *config = NULL, *robot_if = "vcan0", *plant_if = "vcan1";
    static const struct option options[] = {
        {"config", required_argument, NULL, 'c'}, {"robot", required_argument, NULL, 'r'},
        {"plant", required_argument, NULL, 'p'}, {"help", no_argument, NULL, 'h'}, {NULL, 0, NULL, 0}};
    int opt;
    while ((opt = getopt_long(argc, argv, "c:r:p:h", options, NULL)) != -1) {
        switch (opt) {
        case 'c': config = optarg; break;
        case 'r': robot_if = optarg; break;
        case 'p': plant_if = optarg; break;
        default:
            fprintf(opt == 'h' ? stdout : stderr,
                    "usage: c_joint --config JOINT.conf [--robot vcan0] [--plant vcan1]\n"
                    "a joint DSP of the robot bus on raw SocketCAN (docs/protocol.md)\n");
            return opt == 'h' ? 0 : 2;
        }
    }
    if (config == NULL) {
        fprintf(stderr, "error: --config JOINT.conf is required (board_config.py writes one)\n");
        return 2;
    }
    read_config(config, &j.d);
    {
        uint32_t n = (uint32_t)j.d.axis;
        struct can_filter robot[] = {
            {COB_NMT, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG},
            {COB_COMMAND, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG},
            {COB_SDO_REQUEST + n, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG}};
        struct can_filter plant[] = {{COB_SENSORS + n, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG}};
        j.robot = open_can(robot_if, robot, 3);
        j.plant = open_can(plant_if, plant, 1);
    }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    reset_parameters(&j);
    j.state = ST_PRE_OPERATIONAL;
    j.nmt = HB_PRE_OPERATIONAL;
    send_heartbeat(&j, HB_BOOT_UP);
    j.next_heartbeat_ns = now_ns();
    fprintf(stderr, "c_joint: joint-%d on %s (robot) and %s (plant), %s\n", j.d.axis, robot_if,
            plant_if, j.d.realtime ? "real time" : "lockstep");
    while (!stop_requested) {
        struct pollfd fds[2] = {{j.robot, POLLIN, 0}, {j.plant, POLLIN, 0}};
        long long now = now_ns(), deadline = next_deadline(&j);
        int timeout_ms = deadline <= now ? 0 : (int)((deadline - now + 999999) / 1000000);
        if (poll(fds, 2, timeout_ms) < 0 && errno != EINTR)
            break;
        for (int i = 0; i < 2; ++i) {         /* robot bus first: COMMAND before SENSORS */
            struct canfd_frame f;
            ssize_t n;
            if (!(fds[i].revents & POLLIN))
                continue;
            while ((n = recv(fds[i].fd, &f, sizeof f, MSG_DONTWAIT)) > 0) {
                int len = f.len;
                now = now_ns();
                if (n != CAN_MTU && n != CANFD_MTU)
                    continue;
                if (f.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) {
                    j.rejected_frames++;
                    continue;
                }
                if (i == 1)
                    on_sensors(&j, f.data, len, now);
                else if (f.can_id == COB_COMMAND)
                    on_command(&j, f.data, len, now);
                else if (f.can_id == COB_NMT)
                    on_nmt(&j, f.data, len, now);
                else
                    on_sdo(&j, f.data, len, now);
            }
        }
        on_timer(&j, now_ns());
    }
    send_brake(&j, (uint16_t)j.cycle_full);        /* Ctrl-C, SIGTERM: the safe state */
    send_heartbeat(&j, HB_STOPPED);
    close(j.robot);
    close(j.plant);
    return 0;
}
