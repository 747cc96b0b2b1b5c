# The teacher: the ADGenerator behind the Teacher service (or --backend vlm with
# --vlm-url pointing at a served model; put an API key in a Secret and name its
# variable with --vlm-api-key-env).
apiVersion: v1
kind: Service
metadata:
  name: descrl-teacher
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: teacher}
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "9190"
spec:
  selector: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: teacher}
  ports:
    - {name: grpc, port: 50061, targetPort: grpc}
    - {name: metrics, port: 9190, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: descrl-teacher
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: teacher}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: teacher}
  template:
    metadata:
      labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: teacher}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9190"
    spec:
      containers:
        - name: teacher
          image: descrl:0.1.0
          command: [descrl-teacher, serve]
          args:
            - --backend=adgen
            - --checkpoint=/opt/descrl/models/adgen-tiny
            - --addr=0.0.0.0:50061
            - --metrics-addr=0.0.0.0:9190
            - --tls-cert=/etc/descrl/certs/server.pem
            - --tls-key=/etc/descrl/certs/server.key
            - --token-file=/etc/descrl/certs/token
          ports:
            - {name: grpc, containerPort: 50061}
            - {name: metrics, containerPort: 9190}
          readinessProbe:
            httpGet: {path: /metrics, port: metrics}
            periodSeconds: 10
          livenessProbe:
            tcpSocket: {port: grpc}
            initialDelaySeconds: 30
            periodSeconds: 20
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: certs, mountPath: /etc/descrl/certs, readOnly: true}
      volumes:
        - name: certs
          secret: {secretName: descrl-certs, defaultMode: 0400}
