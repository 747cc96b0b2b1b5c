# For clusters with the Prometheus Operator: scrape every DescRL service's metrics
# port (the prometheus.io/* annotations serve plain Prometheus setups).
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: descrl
  labels: {app.kubernetes.io/name: descrl}
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: descrl}
  endpoints:
    - {port: metrics, interval: 15s}
