# Actors: stateless, any number. Scale with `kubectl -n vlngpt scale deployment/actor
# --replicas=N`; each pod names itself after its pod name.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels:
    app.kubernetes.io/name: vlngpt
    app.kubernetes.io/component: actor
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vlngpt
        app.kubernetes.io/component: actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: actor
          image: vlngpt
          workingDir: /var/lib/vlngpt
          command: ["vlngpt"]
          args:
            - --log-level=$(VLNGPT_LOG)
            - --log-format=json
            - actor
            - --name=$(POD_NAME)
            - --learner=$(VLNGPT_LEARNER_ENDPOINT)
            - --replay=$(VLNGPT_REPLAY_ENDPOINTS)
            - --metrics-listen=0.0.0.0:9090
            - --slots=$(VLNGPT_ACTOR_SLOTS)
            - --encoder=$(VLNGPT_ENCODER)
            - --instruction-clauses=$(VLNGPT_INSTRUCTION_CLAUSES)
            - --cache-dir=cache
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
            - name: metrics
              containerPort: 9090
          # embedding the instructions comes before /healthz answers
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
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "1"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: cache
              mountPath: /var/lib/vlngpt/cache
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: cache
          emptyDir: {}
        - name: tmp
          emptyDir: {}
