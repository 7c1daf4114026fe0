# SIMS across a lab: a Zenoh router and one container per service.
# Where Docker runs:  docker compose up --build
# (validated in the tests with `docker-compose config`; no Docker engine runs here)

x-sims: &sims
  build: .
  image: sims:latest
  restart: unless-stopped
  depends_on:
    - router
  environment:
    SIMS_NAMESPACE: ${SIMS_NAMESPACE:-default}
  volumes:
    - ./deploy/sims.toml:/etc/sims/sims.toml:ro
  stop_grace_period: 5s

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    ports:
      - "127.0.0.1:7457:7457"  # loopback only: see docs/deploy.md to serve other hosts
    volumes:
      - ./deploy/router.json5:/etc/zenoh/router.json5:ro

  bridge:
    <<: *sims
    command: ["run", "bridge", "--source", "${SIMS_SOURCE:-sim}", "--config", "/etc/sims/sims.toml"]
    environment:
      SIMS_NAMESPACE: ${SIMS_NAMESPACE:-default}
      # the robot PC's router for SIMS_SOURCE=rmw_zenoh|ros2dds (docs/dvrk.md); the
      # container's own loopback is not the robot's: give the robot PC's address
      SIMS_DVRK__ENDPOINT: ${SIMS_ROBOT:-tcp/127.0.0.1:7447}
    healthcheck:
      test: ["CMD", "sims", "health", "bridge", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  feature-extractor-left:
    <<: *sims
    command: ["run", "feature-extractor", "--arm", "left", "--config", "/etc/sims/sims.toml"]
    healthcheck:
      test: ["CMD", "sims", "health", "feature-extractor", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  feature-extractor-right:
    <<: *sims
    command: ["run", "feature-extractor", "--arm", "right", "--config", "/etc/sims/sims.toml"]
    healthcheck:
      test: ["CMD", "sims", "health", "feature-extractor", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  intent-estimator-left:
    <<: *sims
    command: ["run", "intent-estimator", "--arm", "left", "--impl", "fcm", "--config", "/etc/sims/sims.toml"]
    healthcheck:
      test: ["CMD", "sims", "health", "intent-estimator", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  intent-estimator-right:
    <<: *sims
    command: ["run", "intent-estimator", "--arm", "right", "--impl", "fcm", "--config", "/etc/sims/sims.toml"]
    healthcheck:
      test: ["CMD", "sims", "health", "intent-estimator", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  msf-arbiter:
    <<: *sims
    command: ["run", "msf-arbiter", "--config", "/etc/sims/sims.toml"]
    healthcheck:
      test: ["CMD", "sims", "health", "msf-arbiter", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  trainer:
    <<: *sims
    command: ["run", "trainer", "--config", "/etc/sims/sims.toml"]
    environment:
      SIMS_NAMESPACE: ${SIMS_NAMESPACE:-default}
      SIMS_PROFILES_DIR: /var/lib/sims/profiles
    volumes:
      - ./deploy/sims.toml:/etc/sims/sims.toml:ro
      - profiles:/var/lib/sims/profiles
    healthcheck:
      test: ["CMD", "sims", "health", "trainer", "--mine", "--config", "/etc/sims/sims.toml"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

volumes:
  profiles:
