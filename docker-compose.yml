# The distributed system in containers: a Zenoh router and the three station processes, secure by default.
# On first start the one-shot `certs` service runs `teleop certs` into the named volume `certs` (kept if
# present): a CA, a certificate per station and for the router, and usrpwd credentials. Each service mounts
# only its own folder of that volume, read-only. The router (eclipse/zenoh) loads deploy/zenoh-router.json5:
# TLS with mutual authentication, user/password authentication and access control (deny by default; each
# station may publish only its own keys). So its port may be published. Stations run in client mode with
# scouting off. Without --t0-ns the master announces the shared start t0 once the slave and co-pilot are alive.
# Each station container also runs its Rerun worker (a child process writing that station's .rrd); `docker
# stop` gives a station 10 s, of which closing the recording takes at most 8.
# Run:  docker compose up --build     → signals and recordings in ./runs/compose/
# Then: teleop metrics runs/compose   → runs/compose/metrics.json (measured exactly as `teleop up`)
# New credentials: docker compose down -v (drops the volume), then up again.
# Needs Docker Engine >= 26 (volume subpath mounts).

x-image: &image
  build:
    context: .
    args:
      GIT_SHA: ${GIT_SHA:-unknown}
  image: multi-pilot-teleop:latest

x-station: &station
  <<: *image
  depends_on:
    certs:
      condition: service_completed_successfully
    router:
      condition: service_started
  environment:
    TELEOP_ROUTER: tls/router:7447
    TELEOP_SECURE_DIR: /certs
    TELEOP_OUT: /app/runs/compose
    TELEOP_RUN_ID: compose
    TELEOP_SCENARIO: scenarios/triple_pilot.toml
  # From 500 Hz (the shipped scenario runs at 100 Hz) a station's loop thread asks for SCHED_FIFO
  # (common/runtime.py): granted with CAP_SYS_NICE (or, for a non-root user, an rtprio limit); kernels with
  # real-time group scheduling also need `cpu_rt_runtime`. Otherwise the loop logs it and runs as before.
  cap_add: [SYS_NICE]
  ulimits:
    rtprio: 99
  restart: "no"

services:
  certs:
    <<: *image
    command: ["python", "-m", "teleop.cli", "certs", "--out", "/certs", "--if-missing"]
    volumes:
      - certs:/certs
    restart: "no"

  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    depends_on:
      certs:
        condition: service_completed_successfully
    ports:
      - "7447:7447"
    volumes:
      - ./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro
      - {type: volume, source: certs, target: /certs/router, read_only: true, volume: {subpath: router}}

  slave:
    <<: *station
    command: ["python", "-m", "slave_station", "--scenario", "scenarios/triple_pilot.toml"]
    volumes:
      - ./runs:/app/runs
      - {type: volume, source: certs, target: /certs/slave, read_only: true, volume: {subpath: slave}}

  copilot:
    <<: *station
    command: ["python", "-m", "copilot_station", "--scenario", "scenarios/triple_pilot.toml"]
    volumes:
      - ./runs:/app/runs
      - {type: volume, source: certs, target: /certs/copilot, read_only: true, volume: {subpath: copilot}}

  master:
    <<: *station
    command: ["python", "-m", "master_station", "--scenario", "scenarios/triple_pilot.toml"]
    volumes:
      - ./runs:/app/runs
      - {type: volume, source: certs, target: /certs/master, read_only: true, volume: {subpath: master}}

volumes:
  certs: {}
