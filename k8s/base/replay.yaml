# Replay shards: pod replay-<i> serves shard replay-<i>, its segment log on its own PVC.
apiVersion: v1
kind: Service
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: replay
spec:
  clusterIP: None
  # a shard that cannot write (not ready) still serves samples and must stay resolvable
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: replay
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: replay
spec:
  serviceName: replay
  replicas: 2
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vlngpt
        app.kubernetes.io/component: replay
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: replay
          # the torch-free shard binary in its own small image (Dockerfile target `replay`)
          image: vlngpt-replay
          workingDir: /var/lib/vlngpt
          command: ["vlngpt-replay"]
          args:
            - --log-level=$(VLNGPT_LOG)
            - --log-format=json
            - --name=$(POD_NAME)
            - --listen=0.0.0.0:50051
            - --metrics-listen=0.0.0.0:9090
            - --dir=segments
            - --capacity=$(VLNGPT_REPLAY_CAPACITY)
            - --sync=$(VLNGPT_REPLAY_SYNC)
          envFrom:
            - configMapRef:
                name: vlngpt-config
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: VLNGPT_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: vlngpt-auth
                  key: token
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          readinessProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 5
          # a full or read-only disk makes /healthz 503 (not ready, still sampled from);
          # restarting would not free the disk, so liveness asks /livez
          livenessProbe:
            httpGet:
              path: /livez
              port: metrics
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: segments
              mountPath: /var/lib/vlngpt/segments
  volumeClaimTemplates:
    - metadata:
        name: segments
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
