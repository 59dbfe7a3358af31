# The learner: pre-training (init container, skipped once finished), then online
# fine-tuning from replay, publishing weights to the actors on port 50061.
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50061
      targetPort: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vlngpt
        app.kubernetes.io/component: learner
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
      terminationGracePeriodSeconds: 60
      initContainers:
        - name: pretrain
          image: vlngpt
          workingDir: /var/lib/vlngpt
          command: ["vlngpt"]
          args:
            - --log-level=$(VLNGPT_LOG)
            - --log-format=json
            - pretrain
            - --if-missing
            - --run-dir=state/pretrain
            - --cache-dir=state/cache
            - --preset=$(VLNGPT_PRESET)
            - --iterations=$(VLNGPT_PRETRAIN_ITERATIONS)
            - --encoder=$(VLNGPT_ENCODER)
            - --instruction-clauses=$(VLNGPT_INSTRUCTION_CLAUSES)
            - --eval-episodes=$(VLNGPT_EVAL_EPISODES)
            - --eval-every=$(VLNGPT_EVAL_EVERY)
            - --checkpoint-every=$(VLNGPT_CHECKPOINT_EVERY)
            - --device=$(VLNGPT_DEVICE)
          envFrom:
            - configMapRef:
                name: vlngpt-config
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: state
              mountPath: /var/lib/vlngpt/state
            - name: tmp
              mountPath: /tmp
      containers:
        - name: learner
          image: vlngpt
          workingDir: /var/lib/vlngpt
          command: ["vlngpt"]
          args:
            - --log-level=$(VLNGPT_LOG)
            - --log-format=json
            - learner
            - --linger
            - --listen=0.0.0.0:50061
            - --metrics-listen=0.0.0.0:9090
            - --replay=$(VLNGPT_REPLAY_ENDPOINTS)
            - --init=state/pretrain
            - --run-dir=state/online
            - --cache-dir=state/cache
            - --encoder=$(VLNGPT_ENCODER)
            - --instruction-clauses=$(VLNGPT_INSTRUCTION_CLAUSES)
            - --online-iterations=$(VLNGPT_ONLINE_ITERATIONS)
            - --online-batch-size=$(VLNGPT_ONLINE_BATCH_SIZE)
            - --publish-every=$(VLNGPT_PUBLISH_EVERY)
            - --max-policy-lag=$(VLNGPT_MAX_POLICY_LAG)
            - --seed-trajectories=$(VLNGPT_SEED_TRAJECTORIES)
            - --demo-share=$(VLNGPT_DEMO_SHARE)
            - --online-checkpoint-every=$(VLNGPT_CHECKPOINT_EVERY)
            - --online-eval-every=$(VLNGPT_EVAL_EVERY)
            - --eval-episodes=$(VLNGPT_EVAL_EPISODES)
            - --device=$(VLNGPT_DEVICE)
          envFrom:
            - configMapRef:
                name: vlngpt-config
          env:
            - name: VLNGPT_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: vlngpt-auth
                  key: token
          ports:
            - name: grpc
              containerPort: 50061
            - name: metrics
              containerPort: 9090
          # loading the checkpoint and seeding replay come before /healthz answers
          startupProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 10
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: state
              mountPath: /var/lib/vlngpt/state
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
