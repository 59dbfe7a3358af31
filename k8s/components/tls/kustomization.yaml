# TLS on every gRPC endpoint: servers present tls.crt/tls.key from the Secret vlngpt-tls,
# clients trust its ca.crt. It is mounted at /var/lib/vlngpt/tls (paths relative to the
# working directory, like every other path in the manifests). Clients expect the name
# `vlngpt` in every server's certificate, so one certificate serves any number of shards
# (see k8s/README.md).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: replay-tls.yaml
  - path: learner-tls.yaml
  - path: actor-tls.yaml
