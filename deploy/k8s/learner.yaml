# The learner of one run: a StatefulSet of 1 (a stable name, descrl-learner-0, and its
# own volume for the run directory), behind a headless Service the actors reach it by.
# It always starts with --resume: a fresh volume starts fresh, a restarted pod goes on
# from its newest good checkpoint.
apiVersion: v1
kind: Service
metadata:
  name: descrl-learner
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: learner}
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "9100"
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: descrl-learner
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: learner}
spec:
  replicas: 1
  serviceName: descrl-learner
  selector:
    matchLabels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: learner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      # SIGTERM makes the learner write a final checkpoint; give it time.
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: descrl:0.1.0
          command: [descrl-learner, train]
          args:
            - --config=/etc/descrl/run/run.toml
            - --run-dir=/runs/run
            - --resume
            - --grpc-addr=0.0.0.0:50051
            - --metrics-addr=0.0.0.0:9100
            - --no-shm
            - --tls-cert=/etc/descrl/certs/server.pem
            - --tls-key=/etc/descrl/certs/server.key
            - --token-file=/etc/descrl/certs/token
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          # kubelet's gRPC probe speaks no TLS and sends no token: the probes look at
          # the TCP port and at the metrics endpoint instead.
          readinessProbe:
            httpGet: {path: /metrics, port: metrics}
            periodSeconds: 10
          livenessProbe:
            tcpSocket: {port: grpc}
            initialDelaySeconds: 30
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - {name: run, mountPath: /runs}
            - {name: config, mountPath: /etc/descrl/run, readOnly: true}
            - {name: certs, mountPath: /etc/descrl/certs, readOnly: true}
      volumes:
        - name: config
          configMap: {name: descrl-run}
        - name: certs
          secret: {secretName: descrl-certs, defaultMode: 0400}
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
