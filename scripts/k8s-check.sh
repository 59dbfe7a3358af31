#!/usr/bin/env bash
# Renders the kustomize base and every overlay with `kubectl kustomize` and validates the
# result against the Kubernetes schemas offline (kubernetes-validate, strict: unknown
# fields are errors). Without kubectl on the machine it says so and checks nothing.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if ! command -v kubectl >/dev/null 2>&1; then
  if [ "${CI:-}" = "true" ]; then
    echo "[k8s-check] kubectl not found, and CI=true: the manifests must be checked (scripts/setup.sh installs kubernetes-client)" >&2
    exit 1
  fi
  echo "[k8s-check] kubectl not found: manifests not rendered or validated (install kubectl to check them)"
  exit 0
fi
validate=".venv/bin/kubernetes-validate"
[ -x "$validate" ] || { echo "[k8s-check] $validate missing: run scripts/setup.sh" >&2; exit 1; }
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
status=0
for dir in k8s/base k8s/overlays/*/; do
  dir="${dir%/}"
  name="$(echo "$dir" | tr '/' '_')"
  if ! kubectl kustomize "$dir" > "$out/$name.yaml" 2> "$out/$name.err"; then
    echo "[k8s-check] $dir: kustomize failed:" >&2
    cat "$out/$name.err" >&2
    status=1
    continue
  fi
  if "$validate" --strict --quiet "$out/$name.yaml"; then
    echo "[k8s-check] $dir: $(grep -c '^kind:' "$out/$name.yaml") resources valid"
  else
    echo "[k8s-check] $dir: schema validation failed" >&2
    status=1
  fi
done
exit $status
