/*
 * etb_logic: a throttle ECU written from dbc/etcs.dbc alone (frame layouts from cantools-generated C).
 *
 * Frames. Every frame read is checked for its length and its CRC (byte 0, CRC-8 SAE J1850:
 * poly 0x1D, init 0xFF, final XOR 0xFF, over the two identifier bytes, low first, then payload
 * bytes 1..DLC-1) and, per message, for a fresh 4-bit alive counter; a frame failing either is
 * ignored. The latest ETC_Target and ETC_Sensors are kept.
 *
 * Answers. Every valid, fresh ETC_Status gets exactly one ETC_Command, at once: its own alive
 * counter (+1 per command, the first is 0), the CRC, DLC 4. Nothing else is ever sent, so
 * while no status comes nothing is sent.
 *
 * Fail-safe. Each status is checked against the latest ETC_Sensors: both tracks within
 * 0.25..4.75 V and |TPS1 + TPS2 - 5 V| <= 0.127 V. From the first implausible status on the
 * answer is Enable = 0, VoltageRequest = 0 (the safe state). Ten missing statuses in a row do
 * the same: a status is missing when it has a bad CRC or length, repeats the last counter, is
 * skipped by a counter jump, or when a rig period (an ETC_Target) passes without one; the status
 * that ends such a gap is answered safe. The safe state is left on the 10th consecutive
 * plausible status, which is answered by the law; an implausible one in between restarts the
 * count.
 *
 * Law. PD with feed-forward (spring, preload, air flow, Coulomb friction, damping, J x
 * TargetAccel) and an integral (its zero at 10 rad/s; only within 20 mrad of the target,
 * stopped while clipped at +-12 V, reset on leaving the safe state). Gains are set in rad/s^2
 * (a double closed-loop pole at min(60 rad/s, 0.5 / period): the period is an option of
 * etb_client) and turned into volts through the input gain b, which the rig's two plant
 * profiles have 17x apart (about 1430 rad/s^2 per V on the paper's plant, 84 on the realistic
 * one): it is identified as it goes, by least squares on the plate's motion over each period
 * against ETC_Status.AppliedVoltage, from the strong (cautious) value. A plate that is driven
 * towards a target far away but neither moves there nor speeds up towards it, before the
 * samples outweigh the first guess, makes the estimate smaller (the cautious law pushes too
 * softly to move it).
 */
#include "etb_logic.h"

#include <math.h>
#include <string.h>

#include "etcs.h"

/* The throttle body's nominal mechanics (the same in both plant profiles), SI units. */
#define INERTIA 1.15e-3   /* kg m^2 at the plate */
#define SPRING 0.0247     /* N m/rad */
#define LIMP_HOME 0.0349  /* rad */
#define PRELOAD 0.107     /* N m, limp-home preload */
#define AIRFLOW 0.02      /* N m, closing */
#define COULOMB 0.0048    /* N m */
#define PRELOAD_BAND 0.002 /* rad: the feed-forward's preload sign is linear within this */
#define FRICTION_BAND 0.002 /* rad: and its friction term */
#define OUTPUT_LIMIT 12.0 /* V: the supply */

/* Input gain b [rad/s^2 per V]: the range the identification may find, and where it starts. */
#define GAIN_MIN 30.0
#define GAIN_MAX 3000.0
#define GAIN_PRIOR_WEIGHT 0.5 /* V^2 at 1 kHz: worth half a sample at 1 V; less at longer periods */
#define MOVING 0.05           /* rad/s: slower is standing still (the status quantum is 0.005) */
#define STUCK_DECAY 0.97      /* per millisecond of a plate stuck far from its target */
#define STUCK_DECAY_MIN 0.35  /* per status, at the slowest rates */
#define FAR 0.02              /* rad: on its way (no integrating, and it should move) */

#define OMEGA_MAX 60.0 /* rad/s: closed-loop poles at 1 kHz */
#define OMEGA_T 0.5    /* poles times the period, at most: what a sampled loop holds */
#define INTEGRAL_ZERO 10.0 /* rad/s: the integral's zero, for what the feed-forward misses */

enum { TARGET_SLOT, LIMITS_SLOT, SENSORS_SLOT };

static double clip(double value, double low, double high) { return value < low ? low : value > high ? high : value; }

static double damping(void) {
    /* motor damping, back-EMF and bearings, seen at the plate: n^2 (k_m + k_t k_b / R_a) + k_f */
    return 16.95 * 16.95 * (1.6e-6 + 0.016 * 0.016 / 2.8) + 4.0e-4;
}

static double gain_strong(void) { return 16.95 * 16.95 * 0.016 / 2.8 / INERTIA; }

uint8_t etb_frame_crc(uint32_t id, const uint8_t *data, size_t dlc) {
    uint8_t crc = 0xFF;
    size_t i;
    int bit;
    for (i = 0; i < 2 + (dlc > 0 ? dlc - 1 : 0); i++) {
        crc ^= i == 0 ? (uint8_t)(id & 0xFF) : i == 1 ? (uint8_t)((id >> 8) & 0xFF) : data[i - 1];
        for (bit = 0; bit < 8; bit++)
            crc = (uint8_t)((crc & 0x80) ? (crc << 1) ^ 0x1D : crc << 1);
    }
    return (uint8_t)(crc ^ 0xFF);
}

void etb_init(struct etb_state *state, double period_s) {
    memset(state, 0, sizeof *state);
    state->period_s = period_s;
    state->last_counter[0] = state->last_counter[1] = state->last_counter[2] = -1;
    state->status_counter = -1;
    state->command_counter = 15; /* the first command carries 0 */
    /* a period's rate difference is quantised (0.005 rad/s): a longer period's sample tells more */
    state->prior_weight = GAIN_PRIOR_WEIGHT * fmin(1.0, 0.001 / period_s);
    state->svv = state->prior_weight;
    state->svy = state->prior_weight * gain_strong();
}

double etb_gain(const struct etb_state *state) { return clip(state->svy / state->svv, GAIN_MIN, GAIN_MAX); }

/* --- the input gain's identification ------------------------------------------------------ */

/*
 * One status: applied_v is the voltage in force since the previous one. Over a period with the
 * voltage held, omega' = b V - a omega - load / J gives exactly
 *   omega1 = e^(-aT) omega0 + tau (b V - load / J),  tau = (1 - e^(-aT)) / a,
 * so y = (omega1 - e^(-aT) omega0) / tau + load / J is b V: one least-squares sample.
 */
static void identify(struct etb_state *s, double angle, double rate, double applied_v, int usable, int far,
                     double error) {
    const double a = damping() / INERTIA;
    const double decay = exp(-a * s->period_s);
    const double tau = (1.0 - decay) / a;
    /* a sample's rate difference is quantised (0.005 rad/s): at short periods only large voltages tell */
    const double v_min = clip(3e-4 / tau, 0.02, 0.3);
    double angle0 = s->prev_angle, rate0 = s->prev_rate, mid_angle, mid_rate, load, y, towards, speeding;
    int had = s->have_previous, usable0 = s->prev_usable, far0 = s->prev_far;

    s->have_previous = 1;
    s->prev_angle = angle;
    s->prev_rate = rate;
    s->prev_usable = usable;
    s->prev_far = far;
    if (!had || !usable || !usable0)
        return;
    /* before the first fit: far from the target for two statuses, driven towards it, and neither on its
     * way there nor speeding up towards it (a plate turning round is not a stuck one) */
    towards = error > 0 ? rate : -rate;
    speeding = error > 0 ? rate - rate0 : rate0 - rate;
    if (!s->fitted && far && far0 && error * applied_v > 0 && towards < MOVING && speeding < MOVING &&
        fabs(applied_v) >= 0.05 && fabs(applied_v) < 0.95 * OUTPUT_LIMIT) {
        s->svy *= fmax(pow(STUCK_DECAY, s->period_s / 0.001), STUCK_DECAY_MIN);
        return;
    }
    /* sliding in one direction, clear of the limp-home kink, and driven: the model holds */
    if (fabs(applied_v) < v_min || rate0 * rate <= 0 || fmin(fabs(rate0), fabs(rate)) < MOVING)
        return;
    mid_angle = 0.5 * (angle0 + angle);
    mid_rate = 0.5 * (rate0 + rate);
    if (fabs(mid_angle - LIMP_HOME) < 0.005)
        return;
    load = SPRING * (mid_angle - LIMP_HOME) + (mid_angle > LIMP_HOME ? PRELOAD : -PRELOAD) + AIRFLOW +
           (mid_rate > 0 ? COULOMB : -COULOMB);
    y = (rate - decay * rate0) / tau + load / INERTIA;
    s->svv += applied_v * applied_v;
    s->svy += applied_v * y;
    s->fitted = s->svv >= 2.0 * s->prior_weight; /* the samples outweigh the first guess */
}

/* --- the law ------------------------------------------------------------------------------ */

static double law(struct etb_state *s, double angle, double rate) {
    const double gain = etb_gain(s);
    const double omega = fmin(OMEGA_MAX, OMEGA_T / s->period_s);
    const double kp = omega * omega / gain;                                 /* V/rad */
    const double kd = fmax(0.0, 2.0 * omega - damping() / INERTIA) / gain; /* V s/rad */
    const double ki = omega * omega * INTEGRAL_ZERO / gain;                 /* V/(rad s) */
    const double error = s->target_rad - angle;
    double torque, unclipped, output;

    torque = INERTIA * s->target_accel + damping() * s->target_rate + SPRING * (angle - LIMP_HOME) +
             PRELOAD * clip((s->target_rad - LIMP_HOME) / PRELOAD_BAND, -1.0, 1.0) + AIRFLOW +
             COULOMB * clip(error / FRICTION_BAND, -1.0, 1.0);
    unclipped = kp * error + kd * (s->target_rate - rate) + ki * s->integral + torque / (INERTIA * gain);
    output = clip(unclipped, -OUTPUT_LIMIT, OUTPUT_LIMIT);
    /* anti-windup: no integrating into the limit, nor during a large move */
    if (fabs(error) < FAR && (output == unclipped || (unclipped > 0) != (error > 0)))
        s->integral += error * s->period_s;
    s->last_output = output;
    return output;
}

/* --- supervision -------------------------------------------------------------------------- */

static int valid(uint32_t id, const uint8_t *data, uint8_t dlc, uint8_t length, struct etb_counts *counts) {
    if (dlc != length) {
        counts->length_errors++;
        return 0;
    }
    if (data[0] != etb_frame_crc(id, data, dlc)) {
        counts->crc_errors++;
        return 0;
    }
    return 1;
}

static int fresh(struct etb_state *s, int slot, const uint8_t *data) {
    int counter = data[1] & 0x0F;
    if (s->last_counter[slot] == counter) {
        s->counts.counter_errors++;
        return 0;
    }
    s->last_counter[slot] = counter;
    return 1;
}

static void enter_safe(struct etb_state *s) {
    if (!s->safe) {
        s->safe = 1;
        s->counts.safe_entries++;
    }
    s->plausible_run = 0;
}

/* Statuses missing since the last fresh one, by the best of three counts. */
static int missing(const struct etb_state *s, int lost_by_counter) {
    int by_frames = s->repeated_run + (s->rejected_run > lost_by_counter ? s->rejected_run : lost_by_counter);
    return by_frames > s->targets_since_status - 1 ? by_frames : s->targets_since_status - 1;
}

static void check_missing(struct etb_state *s) {
    if (missing(s, 0) >= ETB_MISSING_LIMIT)
        enter_safe(s);
}

static int plausible(const struct etb_state *s) {
    if (!s->have_tps)
        return 0; /* nothing to check the status against */
    return s->tps1_v >= ETB_TPS_LOW_V && s->tps1_v <= ETB_TPS_HIGH_V && s->tps2_v >= ETB_TPS_LOW_V &&
           s->tps2_v <= ETB_TPS_HIGH_V && fabs(s->tps1_v + s->tps2_v - ETB_TPS_SUM_V) <= ETB_TPS_SUM_TOLERANCE_V;
}

static void command(struct etb_state *s, int enable, double request, struct etb_frame *out) {
    struct etcs_etc_command_t msg;
    memset(&msg, 0, sizeof msg);
    s->command_counter = (uint8_t)((s->command_counter + 1) & 0x0F);
    msg.counter = s->command_counter;
    msg.enable = (uint8_t)enable;
    msg.voltage_request = etcs_etc_command_voltage_request_encode(request);
    memset(out, 0, sizeof *out);
    out->id = ETCS_ETC_COMMAND_FRAME_ID;
    out->dlc = ETCS_ETC_COMMAND_LENGTH;
    etcs_etc_command_pack(out->data, &msg, sizeof out->data);
    out->data[0] = etb_frame_crc(out->id, out->data, out->dlc);
    s->counts.commands++;
}

static int on_status(struct etb_state *s, const uint8_t *data, uint8_t dlc, struct etb_frame *out) {
    struct etcs_etc_status_t status;
    int counter, lost, gap, usable, far;
    double angle, rate;

    if (!valid(ETCS_ETC_STATUS_FRAME_ID, data, dlc, ETCS_ETC_STATUS_LENGTH, &s->counts)) {
        s->rejected_run++;
        check_missing(s);
        return 0;
    }
    etcs_etc_status_unpack(&status, data, dlc);
    counter = status.counter;
    if (counter == s->status_counter) {
        s->counts.counter_errors++;
        s->repeated_run++;
        check_missing(s);
        return 0;
    }
    lost = s->status_counter < 0 ? 0 : (counter - s->status_counter - 1 + 16) % 16;
    gap = missing(s, lost);
    s->status_counter = counter;
    s->rejected_run = s->repeated_run = s->targets_since_status = 0;
    s->counts.statuses++;

    angle = etcs_etc_status_throttle_angle_decode(status.throttle_angle);
    rate = etcs_etc_status_angular_rate_decode(status.angular_rate);
    usable = !(status.end_stop_contact || status.command_timeout);
    far = s->have_target && fabs(s->target_rad - angle) > FAR;
    identify(s, angle, rate, etcs_etc_status_applied_voltage_decode(status.applied_voltage), usable, far,
             s->target_rad - angle);

    if (gap >= ETB_MISSING_LIMIT) {
        enter_safe(s); /* the status that ends a gap is itself faulty */
    } else if (plausible(s)) {
        if (s->safe && ++s->plausible_run >= ETB_RECOVERY_STATUSES) {
            s->safe = 0;
            s->integral = 0.0;
            s->counts.recoveries++;
        }
    } else {
        enter_safe(s);
    }
    if (s->safe || !s->have_target)
        command(s, 0, 0.0, out);
    else
        command(s, 1, law(s, angle, rate), out);
    return 1;
}

int etb_on_frame(struct etb_state *s, uint32_t id, const uint8_t *data, uint8_t dlc, struct etb_frame *out) {
    if (id == ETCS_ETC_STATUS_FRAME_ID)
        return on_status(s, data, dlc, out);
    if (id == ETCS_ETC_TARGET_FRAME_ID) {
        struct etcs_etc_target_t target;
        if (s->status_counter >= 0) {
            s->targets_since_status++; /* a rig period has passed, whatever the frame's state */
            check_missing(s);
        }
        if (!valid(id, data, dlc, ETCS_ETC_TARGET_LENGTH, &s->counts) || !fresh(s, TARGET_SLOT, data))
            return 0;
        etcs_etc_target_unpack(&target, data, dlc);
        s->target_rad = etcs_etc_target_target_angle_decode(target.target_angle);
        s->target_rate = etcs_etc_target_target_rate_decode(target.target_rate);
        s->target_accel = etcs_etc_target_target_accel_decode(target.target_accel);
        s->have_target = 1;
        s->counts.targets++;
    } else if (id == ETCS_ETC_SENSORS_FRAME_ID) {
        struct etcs_etc_sensors_t sensors;
        if (!valid(id, data, dlc, ETCS_ETC_SENSORS_LENGTH, &s->counts) || !fresh(s, SENSORS_SLOT, data))
            return 0;
        etcs_etc_sensors_unpack(&sensors, data, dlc);
        s->tps1_v = etcs_etc_sensors_tps1_voltage_decode(sensors.tps1_voltage);
        s->tps2_v = etcs_etc_sensors_tps2_voltage_decode(sensors.tps2_voltage);
        s->have_tps = 1;
        s->counts.sensors++;
    } else if (id == ETCS_ETC_LIMITS_FRAME_ID) {
        /* read for its counter only: the law keeps the plate on target, well inside any bound */
        if (valid(id, data, dlc, ETCS_ETC_LIMITS_LENGTH, &s->counts))
            fresh(s, LIMITS_SLOT, data);
    }
    return 0;
}
