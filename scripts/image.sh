#!/usr/bin/env bash
# Builds the container images with podman and runs the smoke cluster in them.
#
#   scripts/image.sh [build|smoke|all] [--reduced] [--bin-dir DIR] [--from-source] [--tag TAG]
#
#   build   installs podman, runc and debootstrap when missing (apt-get), makes the Debian
#           base locally when it cannot be pulled (debootstrap --variant=minbase bookworm,
#           imported and tagged as the debian:bookworm-slim the Dockerfile names), stages the
#           binaries, libtorch and MiniLM (scripts/image-artifacts.sh) and builds both
#           targets of the Dockerfile: localhost/vlngpt:TAG and localhost/vlngpt-replay:TAG.
#           Prints the size of every layer; writes target/image/report.txt.
#   smoke   runs the smoke overlay (with TLS) as containers of those images in one podman
#           pod, through cli/tests/k8s_manifests.rs: the cluster must train.
#   all     both (the default).
#
#   --reduced      the image without its libtorch layer (TAG gets a -reduced suffix):
#                  libtorch is mounted read-only from .venv when the containers run. What
#                  `make test` builds: the full image adds about 4 GB of CUDA libraries to
#                  a CI disk budget that cannot hold them twice.
#   --bin-dir DIR  binaries to put in the image (default: a release build, target/release)
#   --from-source  build everything inside the image (the Dockerfile's build stage; needs
#                  the rust:1.95-bookworm image, so a registry)
#   --tag TAG      image tag (default: the workspace version)
#
# Containers run with runc and a containers.conf with `default_ulimits = []`
# (target/image/containers.conf, unless CONTAINERS_CONF names another): on machines that
# cannot set rlimits, crun fails and runc does too with the default ulimits.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
say() { printf '[image] %s\n' "$*"; }
die() { printf '[image] error: %s\n' "$*" >&2; exit 1; }

action=all
reduced=0
bin_dir=""
from_source=0
tag="$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -n 1)"
while [ $# -gt 0 ]; do
  case "$1" in
    build | smoke | all) action="$1" ;;
    --reduced) reduced=1 ;;
    --bin-dir) bin_dir="${2:?--bin-dir needs a directory}"; shift ;;
    --from-source) from_source=1 ;;
    --tag) tag="${2:?--tag needs a tag}"; shift ;;
    -h | --help) sed -n '2,30p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
  shift
done
[ -n "$tag" ] || die "no version in Cargo.toml; pass --tag"
[ "$reduced" = 1 ] && tag="$tag-reduced"
image="localhost/vlngpt:$tag"
replay_image="localhost/vlngpt-replay:$tag"
work="$root/target/image"
mkdir -p "$work"
# what the container test reads: only ever from a build that finished
[ "$action" = smoke ] || rm -f "$work/test-env"
[ "$from_source" = 1 ] && [ "$reduced" = 1 ] && die "--reduced takes the host's binaries; it does not combine with --from-source"
# rootful podman: the test hands volumes to the images' uid 10001, which takes root
[ "$(id -u)" -eq 0 ] || die "run as root (rootful podman; volumes are chowned to the images' user 10001)"

# --- tools ------------------------------------------------------------------------------
# the set this script is tested with (Debian bookworm: podman 4.3 with netavark)
if ! command -v podman >/dev/null 2>&1 || ! command -v runc >/dev/null 2>&1 || ! command -v debootstrap >/dev/null 2>&1; then
  say "installing podman, buildah, runc, debootstrap and uidmap (apt-get)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman buildah runc debootstrap uidmap >/dev/null
fi
if [ -z "${CONTAINERS_CONF:-}" ]; then
  printf '[containers]\ndefault_ulimits = []\n\n[engine]\nruntime = "runc"\n' >"$work/containers.conf"
  export CONTAINERS_CONF="$work/containers.conf"
fi

build() {
  local t0 base="docker.io/library/debian:bookworm-slim"
  t0=$(date +%s)
  rm -f "$work/test-env"
  # --- the Debian base ------------------------------------------------------------------
  if podman image exists "$base"; then
    say "base $base present"
  elif timeout 60 podman pull -q "$base" >/dev/null 2>&1; then
    say "pulled $base"
  else
    say "no registry answers: making $base with debootstrap (minbase bookworm, about a minute)"
    local rootfs="$work/rootfs"
    rm -rf "$rootfs"
    debootstrap --variant=minbase bookworm "$rootfs" "${DEBIAN_MIRROR:-http://deb.debian.org/debian}" \
      >"$work/debootstrap.log" 2>&1 || die "debootstrap failed; see $work/debootstrap.log"
    # what Debian's slim images leave out: documentation, manuals, translations (also from
    # packages installed later, through dpkg's path excludes), apt's caches and lists
    printf '%s\n' 'path-exclude /usr/share/doc/*' 'path-include /usr/share/doc/*/copyright' \
      'path-exclude /usr/share/man/*' 'path-exclude /usr/share/info/*' \
      'path-exclude /usr/share/locale/*' 'path-include /usr/share/locale/locale.alias' \
      | tee "$rootfs/etc/dpkg/dpkg.cfg.d/vlngpt-slim" >/dev/null
    find "$rootfs/usr/share/doc" -type f ! -name copyright -delete
    find "$rootfs/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +
    rm -rf "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
      "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . | podman import --change 'CMD ["bash"]' - "$base" >/dev/null
    rm -rf "$rootfs"
    say "made $base in $(( $(date +%s) - t0 )) s"
  fi

  # --- the artifacts and the build -------------------------------------------------------
  local args=(--network host -f "$root/Dockerfile")
  local ctx
  if [ "$from_source" = 1 ]; then
    ctx="$root"
  else
    if [ -z "$bin_dir" ]; then
      say "release build of vlngpt and vlngpt-replay"
      cargo build --release -p vlngpt -p vlngpt-replay
      bin_dir="$root/target/release"
    fi
    ctx="$work/ctx"
    rm -rf "$ctx"
    mkdir -p "$ctx"
    local torch=full
    [ "$reduced" = 1 ] && torch=none
    bash "$root/scripts/image-artifacts.sh" "$ctx/out" "$bin_dir" --link --torch "$torch"
    args+=(--build-arg ARTIFACTS=prebuilt)
  fi
  # the replay target needs one binary: a context of its own keeps the prebuilt stage
  # from copying libtorch for it
  local replay_ctx="$ctx"
  if [ "$from_source" = 0 ]; then
    replay_ctx="$work/ctx-replay"
    rm -rf "$replay_ctx"
    mkdir -p "$replay_ctx/out/bin"
    cp -al "$ctx/out/bin/vlngpt-replay" "$replay_ctx/out/bin/"
  fi
  say "building $replay_image (Dockerfile target replay)"
  podman build "${args[@]}" --target replay -t "$replay_image" "$replay_ctx" >"$work/build-replay.log" 2>&1 \
    || { tail -n 30 "$work/build-replay.log"; die "podman build --target replay failed; see $work/build-replay.log"; }
  say "building $image (Dockerfile target runtime)"
  podman build "${args[@]}" --target runtime -t "$image" "$ctx" >"$work/build-runtime.log" 2>&1 \
    || { tail -n 30 "$work/build-runtime.log"; die "podman build --target runtime failed; see $work/build-runtime.log"; }
  [ "$from_source" = 1 ] || rm -rf "$ctx" "$replay_ctx"

  # --- what the images hold ----------------------------------------------------------------
  {
    for i in "$image" "$replay_image"; do
      printf '%s: %s MB\n' "$i" "$(( $(podman image inspect --format '{{.Size}}' "$i") / 1000000 ))"
      podman history --format '  {{.Size}}\t{{.CreatedBy}}' "$i" | cut -c1-150
    done
  } | tee "$work/report.txt"
  # what the container test needs to find these images (make test passes it on)
  {
    printf 'VLNGPT_TEST_IMAGE=%s\nVLNGPT_TEST_REPLAY_IMAGE=%s\nCONTAINERS_CONF=%s\n' "$image" "$replay_image" "$CONTAINERS_CONF"
    if [ "$reduced" = 1 ]; then
      printf 'VLNGPT_TEST_TORCH_SITE=%s\n' "$("$root/.venv/bin/python" -c 'import site; print(site.getsitepackages()[0])')"
    fi
  } >"$work/test-env"
  say "built in $(( $(date +%s) - t0 )) s; layers in $work/report.txt, test variables in $work/test-env"
}

smoke() {
  podman image exists "$image" || die "$image is missing: scripts/image.sh build first"
  [ -e "$work/test-env" ] || die "$work/test-env is missing: scripts/image.sh build first"
  say "the smoke overlay with TLS as containers of $image and $replay_image"
  # shellcheck disable=SC2046
  env $(cat "$work/test-env") cargo test --workspace --test k8s_manifests -- --exact \
    the_smoke_overlay_with_tls_trains_as_containers_of_the_images --nocapture
}

case "$action" in
  build) build ;;
  smoke) smoke ;;
  all) build; smoke ;;
esac
