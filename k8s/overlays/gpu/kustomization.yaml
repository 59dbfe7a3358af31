# A GPU cluster: four replay shards, the learner on one nvidia.com/gpu with the paper's
# policy size, 32 actors, TLS on every endpoint. `kubectl apply -k k8s/overlays/gpu`
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/tls
replicas:
  - name: replay
    count: 4
  - name: actor
    count: 32
patches:
  - path: config.yaml
  - path: learner-gpu.yaml
