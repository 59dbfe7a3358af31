# Only vlngpt's actors and learner (and pods labelled vlngpt.io/client=true, such as a
# debugging pod running `vlngpt replay ...`) reach the gRPC ports of replay and the
# learner. The metrics ports stay open to the cluster for Prometheus.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: replay-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: replay
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - key: app.kubernetes.io/component
                operator: In
                values: ["actor", "learner"]
        - podSelector:
            matchLabels:
              vlngpt.io/client: "true"
      ports:
        - port: 50051
          protocol: TCP
    - ports:
        - port: 9090
          protocol: TCP
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: learner
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/component: actor
        - podSelector:
            matchLabels:
              vlngpt.io/client: "true"
      ports:
        - port: 50061
          protocol: TCP
    - ports:
        - port: 9090
          protocol: TCP
---
# actors accept no connections but metrics scrapes
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: actor-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: vlngpt
      app.kubernetes.io/component: actor
  policyTypes: ["Ingress"]
  ingress:
    - ports:
        - port: 9090
          protocol: TCP
