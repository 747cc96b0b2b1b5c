# The actors: replicas = the run's N. A StatefulSet rather than a Deployment because
# each actor needs its own index (its envs are seeded from run.seed and the index):
# the pod's ordinal, read from its name. podManagementPolicy Parallel starts and
# replaces them independently; an actor that loses the learner reconnects and
# registers again by itself.
apiVersion: v1
kind: Service
metadata:
  name: descrl-actor
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: actor}
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "9101"
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: actor}
  ports:
    - {name: metrics, port: 9101, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: descrl-actor
  labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: actor}
spec:
  replicas: 2
  serviceName: descrl-actor
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: descrl, app.kubernetes.io/component: actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
    spec:
      containers:
        - name: actor
          image: descrl:0.1.0
          command: [/bin/sh, -c]
          # The ordinal of descrl-actor-<i> is the actor's index.
          args:
            - >-
              exec descrl-actor
              --learner https://descrl-learner:50051
              --transport grpc
              --teacher https://descrl-teacher:50061
              --name "$POD_NAME"
              --index "${POD_NAME##*-}"
              --metrics-addr 0.0.0.0:9101
              --give-up-after-s 600
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - {name: DESCRL_TLS_CA, value: /etc/descrl/certs/ca.pem}
            - {name: DESCRL_TOKEN_FILE, value: /etc/descrl/certs/token}
          ports:
            - {name: metrics, containerPort: 9101}
          readinessProbe:
            httpGet: {path: /metrics, port: metrics}
            periodSeconds: 10
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: certs, mountPath: /etc/descrl/certs, readOnly: true}
      volumes:
        - name: certs
          secret: {secretName: descrl-certs, defaultMode: 0400}
