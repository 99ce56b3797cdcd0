# docker compose -f docker/compose.yaml up --build
# The service on :8000, Prometheus on :9090 scraping its /metrics, Grafana on :3000 with the
# vadv2 dashboard provisioned (anonymous viewer access).
services:
  vadv2:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
    ports: ["8000:8000", "8001:8001"]
    environment:
      VADV2_THREADS: "0"
      VADV2_MAX_QUEUE_SIZE: "64"
      VADV2_LOG_LEVEL: info
  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports: ["9090:9090"]
    depends_on: [vadv2]
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["3000:3000"]
    depends_on: [prometheus]
