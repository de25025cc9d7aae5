#!/usr/bin/env bash
# Build deploy/Containerfile with podman from a local stand-in for its base image, then run the
# image's CMD as its USER against a fresh /data: REST answers, a map is created with a token and
# kept, no token is refused, SIGTERM stops it cleanly. Exits non-zero when any of that fails.
#
# python:3.11-slim cannot be pulled on our machines, so the stand-in is what that image is made of:
# Debian bookworm (debootstrap, minbase) with its CPython 3.11 and pip, tagged with the base's
# name so that `FROM python:3.11-slim` finds it locally. The build itself is the real one: the
# Containerfile's COPY lines, and its RUN line's `pip install .` fetching the dependencies from the
# package index. Our machines give a container no cgroups, so the build uses chroot isolation and
# the image's CMD runs in a chroot of the image (its filesystem, its user, a private /dev/shm)
# rather than under a container runtime.
#
#   bash scripts/build_container.sh        # as root; installs podman and debootstrap if missing
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive
missing=()
for tool in podman debootstrap curl; do command -v "$tool" > /dev/null || missing+=("$tool"); done
if ((${#missing[@]})); then apt-get update -qq && apt-get install -y -qq "${missing[@]}" > /dev/null; fi

work="$(mktemp -d)"
base="docker.io/library/python:3.11-slim"
image="localhost/tcsm:local-build"
container="tcsm-build-check-$$"
server_pid=""
cleanup() {
    [[ -n "$server_pid" ]] && kill "$server_pid" 2> /dev/null || true
    if [[ -n "${root:-}" ]]; then
        for mount in dev/shm proc dev; do umount "$root/$mount" 2> /dev/null || true; done
    fi
    podman rm -f "$container" > /dev/null 2>&1 || true
    # The image is rebuilt every run: keep only the base, so the machine does not fill up.
    podman rmi -f "$image" > /dev/null 2>&1 || true
    podman image prune -f > /dev/null 2>&1 || true
    rm -rf "$work"
}
trap cleanup EXIT

if ! podman image exists "$base"; then
    echo "build_container: making the stand-in base (Debian bookworm, Python 3.11, pip)"
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates bookworm \
        "$work/rootfs" > "$work/debootstrap.log" || { tail -20 "$work/debootstrap.log"; exit 1; }
    # As in python:3.11-slim, pip installs into the system; and it trusts what this machine trusts.
    cp /etc/ssl/certs/ca-certificates.crt "$work/rootfs/etc/ssl/certs/ca-certificates.crt"
    printf '[global]\nbreak-system-packages = true\nroot-user-action = ignore\ncert = /etc/ssl/certs/ca-certificates.crt\n' \
        > "$work/rootfs/etc/pip.conf"
    tar -C "$work/rootfs" -c . | podman import - "$base" > /dev/null
    rm -rf "$work/rootfs"
fi

started=$(date +%s)
podman build --isolation chroot --pull=never --network host -t "$image" -f deploy/Containerfile . > "$work/build.log" 2>&1 \
    || { tail -40 "$work/build.log"; echo "build_container: podman build failed" >&2; exit 1; }
echo "build_container: built $image in $(( $(date +%s) - started )) s"

# The image's CMD, as its USER, in its WORKDIR, with its ENV and a tokens file where `podman run -v` puts it.
podman create --name "$container" "$image" > /dev/null
root="$(podman mount "$container")"
user="$(podman image inspect --format '{{.Config.User}}' "$image")"
workdir="$(podman image inspect --format '{{.Config.WorkingDir}}' "$image")"
mapfile -t command < <(podman image inspect --format '{{range .Config.Cmd}}{{println .}}{{end}}' "$image" | sed '/^$/d')
mapfile -t environment < <(podman image inspect --format '{{range .Config.Env}}{{println .}}{{end}}' "$image" | sed '/^$/d')
port=18$(( RANDOM % 900 + 100 ))
cat > "$root/etc/tcsm/tokens.toml" << 'EOF'
[[token]]
name = "admin"
secret = "admin-secret-for-the-build-check"
scopes = ["admin"]
maps = ["*"]
EOF
mount --bind /proc "$root/proc" && mount --bind /dev "$root/dev" && mount -t tmpfs -o size=64m,mode=1777 tmpfs "$root/dev/shm"
chroot --userspec="$user:$user" "$root" /usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin "${environment[@]}" HOME="$workdir" TCSM_PORT="$port" \
    TCSM_ZENOH_LISTEN="[\"tcp/127.0.0.1:$(( port + 1000 ))\"]" /bin/sh -c "cd $workdir && exec \"\$@\"" sh "${command[@]}" \
    > "$work/serve.log" 2>&1 &
server_pid=$!
url="http://127.0.0.1:$port"
for _ in $(seq 60); do curl -sf -m 1 "$url/healthz" > /dev/null && break; sleep 1; done
curl -sf -m 5 "$url/healthz" > /dev/null || { cat "$work/serve.log"; echo "build_container: the image's server never answered" >&2; exit 1; }
status=$(curl -s -o /dev/null -w '%{http_code}' -m 5 "$url/v1/maps")
[[ "$status" == 401 ]] || { echo "build_container: a request without a token got $status, not 401" >&2; exit 1; }
curl -sf -m 10 -X POST -H 'Authorization: Bearer admin-secret-for-the-build-check' -H 'content-type: application/json' \
    -d '{"id": "home"}' "$url/v1/maps" > /dev/null || { cat "$work/serve.log"; echo "build_container: creating a map failed" >&2; exit 1; }
kill -TERM "$server_pid"
for _ in $(seq 60); do kill -0 "$server_pid" 2> /dev/null || break; sleep 1; done
if kill -0 "$server_pid" 2> /dev/null; then echo "build_container: SIGTERM did not stop the server" >&2; exit 1; fi
server_pid=""
grep -q "checkpointed every map and closed tcsm.db" "$work/serve.log" \
    || { cat "$work/serve.log"; echo "build_container: the server did not close its database cleanly" >&2; exit 1; }
[[ -s "$root$workdir/tcsm.db" ]] || { echo "build_container: no database in $workdir" >&2; exit 1; }
echo "build_container: the image serves as $user from $workdir: /healthz answers, no token gets 401, a map is created, SIGTERM stops it cleanly"
