# A small CPU-only cluster: two replay shards, one CPU learner, four actors, the small
# policy preset. `kubectl apply -k k8s/overlays/cpu-small`
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
replicas:
  - name: actor
    count: 4
patches:
  - path: config.yaml
  - target:
      kind: StatefulSet
      name: replay
    patch: |-
      - op: replace
        path: /spec/volumeClaimTemplates/0/spec/resources/requests/storage
        value: 5Gi
