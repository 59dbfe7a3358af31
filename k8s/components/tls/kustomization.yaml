# TLS on every gRPC endpoint: servers present tls.crt/tls.key from the Secret vlngpt-tls,
# clients trust its ca.crt. The certificate must name learner and *.replay (see k8s/README.md).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: replay-tls.yaml
  - path: learner-tls.yaml
  - path: actor-tls.yaml
