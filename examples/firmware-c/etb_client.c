/*
 * etb_client: the throttle ECU of etb_logic.c on a raw SocketCAN socket (Linux).
 *
 * It shares none of etcs-hil's code: frame layouts come from the C code that
 * `cantools generate_c_source dbc/etcs.dbc` generates (etcs.h, etcs.c), the CRC, counters,
 * fail-safe and law are its own (etb_logic.c). One process, one socket, no threads: it waits
 * for a frame, hands it to the logic, and writes the logic's answer at once.
 *
 * Usage: etb_client [--period S] [--idle-ms MS] IFACE
 *   IFACE        a SocketCAN interface (vcan0, can0)
 *   --period S   the status period the law is tuned for (default 0.001; the rig's control period)
 *   --idle-ms MS exit 0 after MS ms without a frame, once one has come (default 0: never)
 * Prints READY on stdout once its socket is bound (no frame sent after that is missed), and its
 * counters when it exits: 0 on SIGTERM or SIGINT or when idle, 1 on a socket error, 2 on a bad
 * argument.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <getopt.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <math.h>
#include <net/if.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "etb_logic.h"
#include "etcs.h"

static volatile sig_atomic_t stop_requested;

static void on_signal(int signum) {
    (void)signum;
    stop_requested = 1;
}

static int usage(const char *why) {
    fprintf(stderr, "etb_client: error: %s\nusage: etb_client [--period S] [--idle-ms MS] IFACE\n", why);
    return 2;
}

static int open_socket(const char *iface) {
    const canid_t mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
    struct can_filter filters[4] = {
        {ETCS_ETC_STATUS_FRAME_ID, mask},
        {ETCS_ETC_SENSORS_FRAME_ID, mask},
        {ETCS_ETC_TARGET_FRAME_ID, mask},
        {ETCS_ETC_LIMITS_FRAME_ID, mask},
    };
    struct sockaddr_can addr;
    int sock = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (sock < 0) {
        perror("etb_client: socket(PF_CAN)");
        return -1;
    }
    if (setsockopt(sock, SOL_CAN_RAW, CAN_RAW_FILTER, filters, sizeof filters) != 0) {
        perror("etb_client: CAN_RAW_FILTER");
        close(sock);
        return -1;
    }
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = (int)if_nametoindex(iface);
    if (addr.can_ifindex == 0) {
        fprintf(stderr, "etb_client: no CAN interface %s\n", iface);
        close(sock);
        return -1;
    }
    if (bind(sock, (struct sockaddr *)&addr, sizeof addr) != 0) {
        fprintf(stderr, "etb_client: bind %s: %s\n", iface, strerror(errno));
        close(sock);
        return -1;
    }
    return sock;
}

int main(int argc, char **argv) {
    static const struct option options[] = {
        {"period", required_argument, NULL, 'p'},
        {"idle-ms", required_argument, NULL, 'i'},
        {"help", no_argument, NULL, 'h'},
        {NULL, 0, NULL, 0},
    };
    struct etb_state state;
    struct sigaction action;
    sigset_t blocked, waiting;
    double period_s = 0.001;
    long idle_ms = 0;
    unsigned long send_errors = 0;
    int sock, option, seen_any = 0, rc = 0;
    char *end;

    while ((option = getopt_long(argc, argv, "p:i:h", options, NULL)) != -1) {
        switch (option) {
        case 'p':
            period_s = strtod(optarg, &end);
            if (*end != '\0' || !(period_s >= 1e-5 && period_s <= 1.0))
                return usage("--period: expected seconds between 1e-05 and 1");
            break;
        case 'i':
            idle_ms = strtol(optarg, &end, 10);
            if (*end != '\0' || idle_ms < 0 || idle_ms > 3600000)
                return usage("--idle-ms: expected milliseconds between 0 and 3600000");
            break;
        case 'h':
            printf("usage: etb_client [--period S] [--idle-ms MS] IFACE\n");
            return 0;
        default:
            return usage("unknown option");
        }
    }
    if (optind != argc - 1)
        return usage("expected one interface (vcan0, can0)");

    /* SIGTERM and SIGINT are blocked except inside pselect: a signal can never slip in between
     * the stop check and the wait. */
    memset(&action, 0, sizeof action);
    action.sa_handler = on_signal;
    sigemptyset(&action.sa_mask);
    sigaction(SIGTERM, &action, NULL);
    sigaction(SIGINT, &action, NULL);
    sigemptyset(&blocked);
    sigaddset(&blocked, SIGTERM);
    sigaddset(&blocked, SIGINT);
    sigprocmask(SIG_BLOCK, &blocked, &waiting);
    sigdelset(&waiting, SIGTERM);
    sigdelset(&waiting, SIGINT);

    sock = open_socket(argv[optind]);
    if (sock < 0)
        return 1;
    etb_init(&state, period_s);
    printf("READY\n");
    fflush(stdout);

    while (!stop_requested) {
        struct can_frame frame;
        struct etb_frame out;
        struct timespec idle = {idle_ms / 1000, (idle_ms % 1000) * 1000000L};
        fd_set readable;
        ssize_t got;
        int ready;
        FD_ZERO(&readable);
        FD_SET(sock, &readable);
        ready = pselect(sock + 1, &readable, NULL, NULL, idle_ms > 0 && seen_any ? &idle : NULL, &waiting);
        if (ready < 0) {
            if (errno == EINTR)
                continue;
            perror("etb_client: pselect");
            rc = 1;
            break;
        }
        if (ready == 0)
            break; /* idle: the rig is gone */
        got = read(sock, &frame, sizeof frame);
        if (got != (ssize_t)sizeof frame)
            continue;
        seen_any = 1;
        if (etb_on_frame(&state, frame.can_id, frame.data, frame.can_dlc, &out)) {
            struct can_frame reply;
            memset(&reply, 0, sizeof reply);
            reply.can_id = out.id;
            reply.can_dlc = out.dlc;
            memcpy(reply.data, out.data, out.dlc);
            if (write(sock, &reply, sizeof reply) != (ssize_t)sizeof reply)
                send_errors++;
        }
    }
    printf("etb_client: statuses=%lu sensors=%lu targets=%lu commands=%lu crc_errors=%lu counter_errors=%lu "
           "length_errors=%lu send_errors=%lu safe_entries=%lu recoveries=%lu gain=%.1f\n",
           state.counts.statuses, state.counts.sensors, state.counts.targets, state.counts.commands,
           state.counts.crc_errors, state.counts.counter_errors, state.counts.length_errors, send_errors,
           state.counts.safe_entries, state.counts.recoveries, etb_gain(&state));
    fflush(stdout);
    close(sock);
    return rc;
}
