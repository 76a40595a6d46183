/*
 * etcs_ecu: a firmware-style throttle ECU in C, on raw SocketCAN.
 *
 * Why it exists: it proves that a client sharing none of the project's Python code can
 * drive the emulator. Its only link to the project is the bus contract: frame layouts
 * come from C code that `cantools generate_c_source dbc/etcs.dbc` generates (etcs.h,
 * etcs.c), and it implements the contract's end-to-end protection itself, as firmware
 * would: a CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF) over the two
 * identifier bytes (low first) and payload bytes 1..DLC-1, stored in byte 0, and a
 * 4-bit alive counter, +1 per frame. Frames failing either check are counted and
 * ignored, like the emulator does.
 *
 * The law is a PD controller with a spring feedforward, calibrated for the paper's
 * throttle (Table 2) as constants, the way firmware carries its calibration: one
 * ETC_Command answers each valid ETC_Status, which is all a lock-step emulator needs.
 *
 * Usage: etcs_ecu IFACE [IDLE_MS]. Prints READY once its socket is bound; exits after
 * IDLE_MS (default 1000) without a frame once it has seen one, or on SIGTERM/SIGINT,
 * printing its counters.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <unistd.h>

#include "etcs.h"

/* Paper Table 2 and eq. (5): plate torque per volt n^2 k_t / R_a, inertia J. */
#define GEAR_RATIO 16.95
#define TORQUE_CONSTANT_NM_PER_A 0.016
#define RESISTANCE_OHM 2.8
#define INERTIA_KG_M2 1.15e-3
#define SPRING_NM_PER_RAD 0.0247
#define LIMP_HOME_RAD 0.0349
#define PRELOAD_NM 0.107
#define AIRFLOW_NM 0.02
#define DAMPING_PER_S 23.57 /* (n^2 k_m + k_f + n^2 k_b k_t / R_a) / J */
/* Closed loop: natural frequency 40 rad/s, critically damped. */
#define OMEGA_N_RAD_S 40.0
#define SUPPLY_V 12.0

static volatile sig_atomic_t stop_requested;

static void on_signal(int signum) {
    (void)signum;
    stop_requested = 1;
}

static uint8_t crc8_j1850(uint32_t can_id, const uint8_t *data, size_t length) {
    uint8_t crc = 0xFF;
    uint8_t bytes[2] = {(uint8_t)(can_id & 0xFF), (uint8_t)((can_id >> 8) & 0xFF)};
    size_t i;
    int bit;
    for (i = 0; i < 2 + (length - 1); i++) {
        crc ^= i < 2 ? bytes[i] : data[i - 1];
        for (bit = 0; bit < 8; bit++)
            crc = (uint8_t)((crc & 0x80) ? (crc << 1) ^ 0x1D : crc << 1);
    }
    return (uint8_t)(crc ^ 0xFF);
}

struct freshness {
    int seen;
    uint8_t last;
};

struct counters {
    unsigned long statuses, targets, commands, crc_errors, counter_errors, length_errors, send_errors;
};

/* 1 if the frame's length, CRC and counter are good; counts why not otherwise. */
static int check_frame(const struct can_frame *frame, size_t length, struct freshness *fresh,
                       struct counters *counters) {
    uint8_t counter;
    if (frame->can_dlc != length) {
        counters->length_errors++;
        return 0;
    }
    if (frame->data[0] != crc8_j1850(frame->can_id, frame->data, length)) {
        counters->crc_errors++;
        return 0;
    }
    counter = frame->data[1] & 0x0F;
    if (fresh->seen && counter == fresh->last) {
        counters->counter_errors++;
        return 0;
    }
    fresh->seen = 1;
    fresh->last = counter;
    return 1;
}

int main(int argc, char **argv) {
    const double gain = GEAR_RATIO * GEAR_RATIO * TORQUE_CONSTANT_NM_PER_A / RESISTANCE_OHM;
    const double kp = OMEGA_N_RAD_S * OMEGA_N_RAD_S * INERTIA_KG_M2 / gain;
    const double kd = (2.0 * OMEGA_N_RAD_S - DAMPING_PER_S) * INERTIA_KG_M2 / gain;
    struct can_filter filters[2] = {
        {ETCS_ETC_STATUS_FRAME_ID, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG},
        {ETCS_ETC_TARGET_FRAME_ID, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG},
    };
    struct sockaddr_can addr;
    struct counters counters;
    struct freshness status_fresh = {0, 0}, target_fresh = {0, 0};
    double target_rad = 0.0, target_rate = 0.0;
    int have_target = 0, seen_any = 0;
    uint8_t command_counter = 0;
    long idle_ms = argc > 2 ? strtol(argv[2], NULL, 10) : 1000;
    int sock;

    if (argc < 2) {
        fprintf(stderr, "usage: %s IFACE [IDLE_MS]\n", argv[0]);
        return 2;
    }
    memset(&counters, 0, sizeof counters);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    sock = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (sock < 0) {
        perror("socket(PF_CAN)");
        return 1;
    }
    if (setsockopt(sock, SOL_CAN_RAW, CAN_RAW_FILTER, filters, sizeof filters) != 0) {
        perror("CAN_RAW_FILTER");
        return 1;
    }
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = (int)if_nametoindex(argv[1]);
    if (addr.can_ifindex == 0 || bind(sock, (struct sockaddr *)&addr, sizeof addr) != 0) {
        perror(argv[1]);
        return 1;
    }
    printf("READY\n");
    fflush(stdout);

    while (!stop_requested) {
        struct can_frame frame;
        struct timeval wait = {seen_any ? idle_ms / 1000 : 60, seen_any ? (idle_ms % 1000) * 1000 : 0};
        fd_set readable;
        ssize_t got;
        FD_ZERO(&readable);
        FD_SET(sock, &readable);
        got = select(sock + 1, &readable, NULL, NULL, &wait);
        if (got < 0) {
            if (errno == EINTR)
                continue;
            perror("select");
            return 1;
        }
        if (got == 0)
            break; /* idle: the emulator is gone */
        got = read(sock, &frame, sizeof frame);
        if (got != (ssize_t)sizeof frame)
            continue;
        seen_any = 1;
        if (frame.can_id == ETCS_ETC_TARGET_FRAME_ID) {
            struct etcs_etc_target_t target;
            if (!check_frame(&frame, ETCS_ETC_TARGET_LENGTH, &target_fresh, &counters))
                continue;
            etcs_etc_target_unpack(&target, frame.data, frame.can_dlc);
            target_rad = etcs_etc_target_target_angle_decode(target.target_angle);
            target_rate = etcs_etc_target_target_rate_decode(target.target_rate);
            have_target = 1;
            counters.targets++;
        } else if (frame.can_id == ETCS_ETC_STATUS_FRAME_ID) {
            struct etcs_etc_status_t status;
            struct etcs_etc_command_t command;
            struct can_frame out;
            double theta, omega, volts = 0.0;
            if (!check_frame(&frame, ETCS_ETC_STATUS_LENGTH, &status_fresh, &counters))
                continue;
            etcs_etc_status_unpack(&status, frame.data, frame.can_dlc);
            counters.statuses++;
            theta = etcs_etc_status_throttle_angle_decode(status.throttle_angle);
            omega = etcs_etc_status_angular_rate_decode(status.angular_rate);
            memset(&command, 0, sizeof command);
            if (have_target) {
                double offset = target_rad - LIMP_HOME_RAD;
                double feedforward =
                    (SPRING_NM_PER_RAD * offset + AIRFLOW_NM + (offset > 0 ? PRELOAD_NM : -PRELOAD_NM)) / gain;
                volts = feedforward + kp * (target_rad - theta) + kd * (target_rate - omega);
                if (volts > SUPPLY_V)
                    volts = SUPPLY_V;
                if (volts < -SUPPLY_V)
                    volts = -SUPPLY_V;
                command.enable = 1;
            }
            command.voltage_request = etcs_etc_command_voltage_request_encode(volts);
            command.counter = command_counter;
            command_counter = (uint8_t)((command_counter + 1) & 0x0F);
            memset(&out, 0, sizeof out);
            out.can_id = ETCS_ETC_COMMAND_FRAME_ID;
            out.can_dlc = ETCS_ETC_COMMAND_LENGTH;
            etcs_etc_command_pack(out.data, &command, sizeof out.data);
            out.data[0] = crc8_j1850(out.can_id, out.data, ETCS_ETC_COMMAND_LENGTH);
            if (write(sock, &out, sizeof out) != (ssize_t)sizeof out)
                counters.send_errors++;
            else
                counters.commands++;
        }
    }
    printf("etcs_ecu: statuses=%lu targets=%lu commands=%lu crc_errors=%lu counter_errors=%lu "
           "length_errors=%lu send_errors=%lu kp=%.4f kd=%.5f\n",
           counters.statuses, counters.targets, counters.commands, counters.crc_errors, counters.counter_errors,
           counters.length_errors, counters.send_errors, kp, kd);
    close(sock);
    return 0;
}
