global:
  scrape_interval: 5s
scrape_configs:
  - job_name: vadv2
    metrics_path: /metrics
    static_configs:
      - targets: ["vadv2:8000"]
