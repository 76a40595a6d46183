# The rig in containers: an emulator, the reference ECU and a recorder, each a container of
# its own, on one CAN bus. From the repository's root:
#
#   docker compose -f docker/compose.yaml --profile multicast up     any host: udp_multicast on a user network
#   docker compose -f docker/compose.yaml --profile vcan up          Linux host with vcan0 (network_mode: host)
#   docker compose -f docker/compose.yaml --profile test run --rm verdict
#                                                                    run a scenario, judge the recorded log,
#                                                                    exit with the verdict (0 pass, 1 fail)
#
# Settings (environment variables, with their defaults):
#   ETCS_SCENARIO=scenarios/case1.yaml   inside the image (/rig/scenarios); mount your own with ETCS_SCENARIOS
#   ETCS_SCENARIOS=../scenarios          the host folder mounted read-only at /rig/scenarios
#   ETCS_LAW=ablf                        the reference ECU's law: ablf, qlf, pid
#   ETCS_CLOCK=lockstep                  the emulator's clock: lockstep (deterministic) or realtime
#   ETCS_OUT=../out/rig                  host folder for the logs and reports (the container user must write it:
#                                        ETCS_UID=$(id -u) ETCS_GID=$(id -g) runs the containers as you)
#   ETCS_GROUP=239.74.163.2              the multicast group of the udp_multicast bus
#   ETCS_CAN_CHANNEL=vcan0               the host's SocketCAN interface (vcan profile)
#   ETCS_IMAGE=etcs-hil:latest           the image (built from docker/Dockerfile when missing)
#
# Startup order comes from the health checks (a node is healthy once its loop runs): the
# recorder first, then the ECU, then the emulator; `etcs-hil record` stops once the bus has
# been silent for 3 s, and the verdict service judges its log.
name: etcs-rig

x-node: &node
  image: ${ETCS_IMAGE:-etcs-hil:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
  user: "${ETCS_UID:-10001}:${ETCS_GID:-10001}"
  volumes:
    - ${ETCS_OUT:-../out/rig}:/rig/out
    - ${ETCS_SCENARIOS:-../scenarios}:/rig/scenarios:ro
  stop_grace_period: 10s
  # The image's check, more often, so that the next node starts soon after this one is up.
  healthcheck:
    test: ["CMD", "python3", "-m", "etcs_common.heartbeat", "--max-age", "5"]
    interval: 1s
    timeout: 3s
    retries: 3
    start_period: 60s

x-multicast: &multicast
  <<: *node
  profiles: [multicast, test]
  networks: [can]

x-vcan: &vcan
  <<: *node
  profiles: [vcan]
  network_mode: host

services:
  # --- udp_multicast on a user network (profiles multicast and test) ---------------------------
  recorder:
    <<: *multicast
    command: >-
      etcs-hil record out/rig.log -i udp_multicast -c ${ETCS_GROUP:-239.74.163.2}
      --idle-timeout 3 --start-timeout 300

  controller:
    <<: *multicast
    command: >-
      etcs-controller ${ETCS_SCENARIO:-scenarios/case1.yaml} --law ${ETCS_LAW:-ablf} --report out/controller.json
      -i udp_multicast -c ${ETCS_GROUP:-239.74.163.2}
    depends_on:
      recorder: {condition: service_healthy}

  emulator:
    <<: *multicast
    command: >-
      etcs-emulator ${ETCS_SCENARIO:-scenarios/case1.yaml} --clock ${ETCS_CLOCK:-lockstep} --out out/emulator
      --no-plot -i udp_multicast -c ${ETCS_GROUP:-239.74.163.2}
    depends_on:
      recorder: {condition: service_healthy}
      controller: {condition: service_healthy}

  # --- the verdict on the recorder's log (profile test) ----------------------------------------
  # Plant time from the status counter (--time-base cycle): the emulator's plant time is tick x
  # period under either clock, while the recorder's timestamps are its wall clock, and a
  # lock-step run that happens to go at about one period per millisecond looks like real time.
  # --fail-on coverage: a log that misses part of the scenario (a recorder that joined late)
  # fails rather than passing on the part it saw.
  verdict:
    <<: *node
    profiles: [test]
    network_mode: none
    healthcheck: {disable: true}
    command: >-
      etcs-hil report out/rig.log --scenario ${ETCS_SCENARIO:-scenarios/case1.yaml} --time-base cycle
      --fail-on coverage --out out/report --junit out/report/junit.xml --no-plot
    depends_on:
      # started, not completed: the emulator exits 1 when the run broke a bound, and that run is judged too
      emulator: {condition: service_started}
      recorder: {condition: service_completed_successfully}

  # --- SocketCAN on the host's vcan0 or CAN adapter (profile vcan) -----------------------------
  recorder-vcan:
    <<: *vcan
    command: >-
      etcs-hil record out/rig.log -i socketcan -c ${ETCS_CAN_CHANNEL:-vcan0} --idle-timeout 3 --start-timeout 300

  controller-vcan:
    <<: *vcan
    command: >-
      etcs-controller ${ETCS_SCENARIO:-scenarios/case1.yaml} --law ${ETCS_LAW:-ablf} --report out/controller.json
      -i socketcan -c ${ETCS_CAN_CHANNEL:-vcan0}
    depends_on:
      recorder-vcan: {condition: service_healthy}

  emulator-vcan:
    <<: *vcan
    command: >-
      etcs-emulator ${ETCS_SCENARIO:-scenarios/case1.yaml} --clock ${ETCS_CLOCK:-realtime} --out out/emulator
      --no-plot -i socketcan -c ${ETCS_CAN_CHANNEL:-vcan0}
    depends_on:
      recorder-vcan: {condition: service_healthy}
      controller-vcan: {condition: service_healthy}

networks:
  # Not `internal: true`: Docker's isolation rules drop multicast on internal networks (no frame arrives).
  can: {}
