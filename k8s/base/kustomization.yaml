# vlngpt on Kubernetes: replay shards (StatefulSet, one PVC each), one learner
# (StatefulSet with a PVC for checkpoints; pre-training runs in its init container), and
# actors (Deployment: scale with `kubectl scale deployment/actor --replicas=N`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vlngpt
labels:
  - pairs:
      app.kubernetes.io/part-of: vlngpt
    includeSelectors: false
resources:
  - namespace.yaml
  - config.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
  - network-policy.yaml
images:
  - name: vlngpt
    newTag: 0.1.0
  - name: vlngpt-replay
    newTag: 0.1.0
