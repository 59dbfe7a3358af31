# A few-minute run with the smallest budgets, for checking that a cluster (or the
# manifests themselves, see cli/tests/k8s_manifests.rs) works end to end.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
replicas:
  - name: actor
    count: 2
patches:
  - path: config.yaml
