apiVersion: 1
providers:
  - name: vadv2
    folder: vadv2
    type: file
    options:
      path: /var/lib/grafana/dashboards
