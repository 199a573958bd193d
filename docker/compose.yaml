# FOREWARN on one host: two service replicas, a zenoh router, Prometheus and Grafana.
#   docker compose -f docker/compose.yaml up --build
# HTTP: replicas on localhost:8000 and :8001 (each has /dashboard); zenoh router: tcp/localhost:7447;
# Prometheus: http://localhost:9090; Grafana: http://localhost:3000 (dashboard "FOREWARN service").
# Your own bundle: FOREWARN_BUNDLES_DIR=/path/to/bundles FOREWARN_BUNDLE=/bundles/<name> docker compose ... up
name: forewarn

services:
  zenoh:
    image: eclipse/zenoh:1.10.2  # the version of the eclipse-zenoh Python package the service uses
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

  forewarn:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: forewarn:cpu
    restart: unless-stopped
    deploy:
      replicas: 2
      resources:
        limits: {cpus: "2", memory: 4g}
    environment:
      FOREWARN_BUNDLE: ${FOREWARN_BUNDLE:-/app/bundles/cup}
      FOREWARN_PORT: "8000"
      FOREWARN_TORCH_THREADS: "2"
      # replicas are zenoh clients of the router; robots reach any replica through it
      FOREWARN_ZENOH_MODE: client
      FOREWARN_ZENOH_CONNECT: '["tcp/zenoh:7447"]'
      FOREWARN_ZENOH_LISTEN: "[]"
      FOREWARN_ZENOH_MULTICAST_SCOUTING: "false"
    volumes:
      - ${FOREWARN_BUNDLES_DIR:-../bundles}:/bundles:ro
    ports:
      - "8000-8001:8000"
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/forewarn-healthcheck"]
      interval: 15s
      timeout: 5s
      start_period: 180s
      retries: 3
    stop_grace_period: 40s  # the engine drains for up to 30 s (FOREWARN_DRAIN_TIMEOUT_S)
    depends_on:
      zenoh:
        condition: service_started

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - forewarn

  grafana:
    image: grafana/grafana:12.1.0
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/forewarn.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus

volumes:
  prometheus-data:
  grafana-data:
