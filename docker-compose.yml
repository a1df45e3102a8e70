# The distributed system in containers: a Zenoh router and the three station processes.
# Stations run in client mode against the router with scouting off. The router's port stays on the
# compose network (not published to the host) until authentication and TLS exist (security issue).
# Without --t0-ns the master announces the shared start t0 once the slave and co-pilot are alive.
# Run:  docker compose up --build     → signals and recordings in ./runs/compose/
# Then: teleop metrics runs/compose   → runs/compose/metrics.json (measured exactly as `teleop up`)

x-station: &station
  build:
    context: .
    args:
      GIT_SHA: ${GIT_SHA:-unknown}
  image: multi-pilot-teleop:latest
  depends_on:
    - router
  volumes:
    - ./runs:/app/runs
  environment:
    TELEOP_ROUTER: tcp/router:7447
    TELEOP_OUT: /app/runs/compose
    TELEOP_RUN_ID: compose
    TELEOP_SCENARIO: scenarios/triple_pilot.toml
  restart: "no"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-l", "tcp/[::]:7447", "--no-multicast-scouting"]
    expose:
      - "7447"

  slave:
    <<: *station
    command: ["python", "-m", "slave_station", "--scenario", "scenarios/triple_pilot.toml"]

  copilot:
    <<: *station
    command: ["python", "-m", "copilot_station", "--scenario", "scenarios/triple_pilot.toml"]

  master:
    <<: *station
    command: ["python", "-m", "master_station", "--scenario", "scenarios/triple_pilot.toml"]
