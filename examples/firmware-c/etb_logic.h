/*
 * etb_logic: the throttle ECU's logic, with no bus and no clock (etb_logic.c says what it does).
 *
 * Frames go in one at a time (etb_on_frame), and the frame to send in answer comes out: an
 * ETC_Command for a valid, fresh ETC_Status, nothing for anything else. The caller owns the
 * bus (etb_client.c: SocketCAN); a test can drive this file with made-up frames.
 */
#ifndef ETB_LOGIC_H
#define ETB_LOGIC_H

#include <stddef.h>
#include <stdint.h>

/* The contract's fail-safe thresholds (README.md, "What any firmware on this contract must do"). */
#define ETB_TPS_LOW_V 0.25
#define ETB_TPS_HIGH_V 4.75
#define ETB_TPS_SUM_V 5.0
#define ETB_TPS_SUM_TOLERANCE_V 0.127
#define ETB_MISSING_LIMIT 10      /* missing statuses in a row: the safe state */
#define ETB_RECOVERY_STATUSES 10  /* consecutive plausible statuses: leave it */

struct etb_frame {
    uint32_t id;
    uint8_t dlc;
    uint8_t data[8];
};

struct etb_counts {
    unsigned long statuses, sensors, targets, commands, crc_errors, counter_errors, length_errors, safe_entries,
        recoveries;
};

struct etb_state {
    double period_s;
    /* latest valid, fresh inputs */
    int have_target, have_tps;
    double target_rad, target_rate, target_accel, tps1_v, tps2_v;
    int last_counter[3]; /* ETC_Target, ETC_Limits, ETC_Sensors; -1 = none yet */
    /* status supervision */
    int status_counter; /* -1 = no status yet */
    int rejected_run, repeated_run, targets_since_status, plausible_run;
    int safe;
    uint8_t command_counter;
    /* the law */
    double integral, last_output;
    /* the input gain's identification */
    double prior_weight, svv, svy;
    int fitted, have_previous;
    double prev_angle, prev_rate;
    int prev_usable, prev_far;
    struct etb_counts counts;
};

/* The contract's CRC-8 SAE J1850 of a frame: identifier low and high byte, then payload bytes 1..dlc-1. */
uint8_t etb_frame_crc(uint32_t id, const uint8_t *data, size_t dlc);

/* period_s: the status period the law is tuned for (the rig's control period). */
void etb_init(struct etb_state *state, double period_s);

/* Take one received frame; returns 1 and fills *out when a command is to be sent, else 0. */
int etb_on_frame(struct etb_state *state, uint32_t id, const uint8_t *data, uint8_t dlc, struct etb_frame *out);

/* The identified input gain [rad/s^2 per V] (for diagnostics). */
double etb_gain(const struct etb_state *state);

#endif
