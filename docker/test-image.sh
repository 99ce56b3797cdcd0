#!/usr/bin/env bash
# Build the images of docker/Dockerfile with podman and run them for real; no registry needed.
#
#   docker/test-image.sh [runtime] [ray] [trainer]     (default: all three; run as root)
#
# 1. base: a Debian bookworm rootfs with python3 + venv (mmdebstrap or debootstrap), imported
#    as localhost/vadv2-debian-python:bookworm (built once, then reused), passed as BASE_IMAGE.
# 2. runtime: build, run (host network, port $VADV2_TEST_PORT), wait for the HEALTHCHECK and
#    /readyz, a scene /plan, an image (PNG) /plan and a bad request (4xx envelope); non-root, no
#    torch, image size, start-to-ready time. Then Debian's prometheus (promtool checks
#    docker/prometheus.yml) scrapes the container, traffic, every Grafana dashboard query must
#    return series. Then podman stop and a clean exit (code 0).
# 3. ray: RAY_IMAGE = the same Debian base with a "ray" user (Ray's own image needs a registry),
#    `serve run` one replica in the container, one /plan through Ray's proxy, clean stop.
# 4. trainer: build, `vadv2-train --help`, torch imports.
#
# Skips with one line (exit 0) where podman cannot run; fails (exit 1) when an image does not
# build or misbehaves. Work files (rootfs tarball, logs, Prometheus data): $VADV2_TEST_WORK
# (/tmp/vadv2-test-image). Podman's layer cache makes a rerun cheap while the sources are unchanged.
# VADV2_TEST_REF=HEAD (any commit) builds from `git archive` of that commit instead of the working
# tree, e.g. while uncommitted edits are under way in the checkout.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
WORK=${VADV2_TEST_WORK:-/tmp/vadv2-test-image}
PORT=${VADV2_TEST_PORT:-18000}
GRPC_PORT=${VADV2_TEST_GRPC_PORT:-18001} # host networking: not the default 8001 a dev server may hold
PROM_PORT=${VADV2_TEST_PROM_PORT:-19090}
RAY_PORT=8000 # Ray Serve's proxy port under `serve run`
BASE=localhost/vadv2-debian-python:bookworm
TAG=test
TARGETS=("$@")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=(runtime ray trainer)
PROBE=(python3 "$ROOT/docker/test_image_probe.py")
T0=$SECONDS

say() { echo "test-image: $*"; }
skip() {
    echo "test-image: skipped: $*"
    exit 0
}
fail() {
    echo "test-image: FAIL: $*" >&2
    exit 1
}
want() { [[ " ${TARGETS[*]} " == *" $1 "* ]]; }
mb() { pm image inspect --format '{{.Size}}' "$1" | awk '{printf "%.0f MB", $1 / 1e6}'; }

# ---- can podman run here? ---------------------------------------------------------------------
command -v podman >/dev/null || skip "podman is not installed (apt-get install podman runc mmdebstrap prometheus)"
command -v runc >/dev/null || skip "runc is not installed (podman's default crun fails on cgroup v1 hosts)"
command -v python3 >/dev/null || skip "python3 is not installed"
[ "$(id -u)" = 0 ] || skip "needs root (rootful podman, mmdebstrap)"
mkdir -p "$WORK"
if [ -z "${CONTAINERS_CONF:-}" ]; then
    # The settings podman needs on these hosts (shared/reference/containers.md).
    cat >"$WORK/containers.conf" <<'CONF'
[containers]
default_ulimits = []
pids_limit = 0
[engine]
cgroup_manager = "cgroupfs"
CONF
    export CONTAINERS_CONF=$WORK/containers.conf
fi
pm() { podman --runtime runc "$@"; }
if ! err=$(pm info 2>&1 >/dev/null); then skip "podman cannot run here: $(echo "$err" | tail -1)"; fi

# ---- the base image ---------------------------------------------------------------------------
if ! pm image exists "$BASE"; then
    # Like python:3.11-slim: no documentation, manual pages or translations.
    hook='chroot "$1" python3 -m venv /opt/python && rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*.bin \
        "$1"/usr/share/doc/* "$1"/usr/share/man/* "$1"/usr/share/info/* "$1"/usr/share/locale/*'
    say "building $BASE (Debian bookworm, python3, venv at /opt/python)"
    if command -v mmdebstrap >/dev/null; then
        mmdebstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
            --customize-hook="$hook" bookworm "$WORK/base.tar" >"$WORK/base.log" 2>&1 ||
            skip "mmdebstrap could not build a Debian rootfs (no Debian mirror?): $WORK/base.log"
    elif command -v debootstrap >/dev/null; then
        rm -rf "$WORK/rootfs"
        { debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$WORK/rootfs" &&
            bash -c "$hook" _ "$WORK/rootfs" && tar -C "$WORK/rootfs" -cf "$WORK/base.tar" .; } >"$WORK/base.log" 2>&1 ||
            skip "debootstrap could not build a Debian rootfs (no Debian mirror?): $WORK/base.log"
        rm -rf "$WORK/rootfs"
    else
        skip "neither mmdebstrap nor debootstrap is installed"
    fi
    pm import --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' "$WORK/base.tar" "$BASE" >/dev/null 2>&1
    rm -f "$WORK/base.tar"
fi
if ! err=$(pm run --rm --network host "$BASE" python -c pass 2>&1); then
    skip "podman cannot run a container here: $(echo "$err" | tail -1)"
fi
say "base $BASE: $(mb "$BASE"), $(pm run --rm --network host "$BASE" python --version)"

# ---- the host's pip configuration, for the RUN pip install lines ------------------------------
# `pip config list` merges the host's files and PIP_* variables; they go in as the build's
# /etc/pip.conf, with the local paths they name (wheel folders, file:// indexes, certificates,
# constraints) mounted read-only at the same places.
# --format docker: the OCI format has no HEALTHCHECK (podman drops it with a warning).
BUILD_OPTS=(--network host --format docker)
PIP=$(command -v pip3 || command -v pip || echo "$ROOT/.venv/bin/pip")
if [ -x "$PIP" ] && "$PIP" config list >"$WORK/pip-config.txt" 2>/dev/null && [ -s "$WORK/pip-config.txt" ]; then
    python3 - "$WORK/pip-config.txt" "$WORK/pip.conf" "$WORK/pip-mounts.txt" <<'PY'
import ast, configparser, os, socket, sys
src, conf, mounts = sys.argv[1:]
cp = configparser.ConfigParser(interpolation=None)
paths = set()
for line in open(src):
    key, _, value = line.strip().partition("=")
    section, _, name = key.rpartition(".")
    section = "global" if section in (":env:", "") else section
    value = ast.literal_eval(value)
    cp.setdefault(section, {})
    cp[section][name] = value
    for token in value.split():
        path = token[len("file://"):] if token.startswith("file://") else token
        if path.startswith("/") and os.path.exists(path):
            # A file:// simple index links to its files beside it: mount the folder above.
            paths.add(os.path.dirname(path.rstrip("/")) if path.rstrip("/").endswith("/simple") else path)
try:
    socket.getaddrinfo("download.pytorch.org", 443)
except OSError:  # the trainer's extra index is unreachable: do not retry it for every package
    cp.setdefault("global", {})
    cp["global"]["retries"] = "1"
with open(conf, "w") as f:
    cp.write(f)
open(mounts, "w").write("".join(p + "\n" for p in sorted(paths)))
PY
    BUILD_OPTS+=(-v "$WORK/pip.conf:/etc/pip.conf:ro")
    while read -r p; do BUILD_OPTS+=(-v "$p:$p:ro"); done <"$WORK/pip-mounts.txt"
    say "host pip configuration passed to the builds: $(paste -sd' ' "$WORK/pip-mounts.txt")"
fi

CONTEXT=$ROOT
if [ -n "${VADV2_TEST_REF:-}" ]; then
    CONTEXT=$WORK/context
    rm -rf "$CONTEXT" && mkdir -p "$CONTEXT"
    git -C "$ROOT" archive "$VADV2_TEST_REF" | tar -x -C "$CONTEXT"
    say "building from $VADV2_TEST_REF ($(git -C "$ROOT" rev-parse --short "$VADV2_TEST_REF")), not the working tree"
fi
BUILD_OPTS+=(--ignorefile "$CONTEXT/docker/Dockerfile.dockerignore")

build() { # target tag [build args...]
    local target=$1 tag=$2 start=$SECONDS
    shift 2
    say "building --target $target -> $tag"
    pm build "${BUILD_OPTS[@]}" --target "$target" "$@" -t "$tag" -f "$CONTEXT/docker/Dockerfile" "$CONTEXT" \
        >"$WORK/build-$target.log" 2>&1 || {
        tail -20 "$WORK/build-$target.log" >&2
        fail "build of $target failed: $WORK/build-$target.log"
    }
    say "built $tag in $((SECONDS - start)) s: $(mb "$tag")"
}

stop_clean() { # name [log line]: podman stop (SIGTERM); the exit code must be 0 (and the line logged)
    local name=$1 start=$SECONDS
    pm stop -t 40 "$name" >/dev/null 2>>"$WORK/podman.log"
    local code
    code=$(pm inspect --format '{{.State.ExitCode}}' "$name")
    pm logs "$name" >"$WORK/$name.log" 2>&1 || true
    [ "$code" = 0 ] || {
        tail -20 "$WORK/$name.log" >&2
        fail "$name exited with $code after podman stop"
    }
    [ -z "${2:-}" ] || grep -q "$2" "$WORK/$name.log" || fail "$name: no \"$2\" in its log after podman stop"
    say "$name stopped in $((SECONDS - start)) s, exit code 0${2:+, \"$2\" logged} (log: $WORK/$name.log)"
    pm rm "$name" >/dev/null 2>>"$WORK/podman.log"
}

PROM_PID=
cleanup() {
    [ -z "$PROM_PID" ] || kill "$PROM_PID" 2>/dev/null || true
    for c in vadv2-test-runtime vadv2-test-ray; do
        if pm container exists "$c"; then
            pm logs "$c" >"$WORK/$c.log" 2>&1 || true
            pm rm -f -t 5 "$c" >/dev/null 2>&1 || true
            say "left over $c removed; its log: $WORK/$c.log"
        fi
    done
}
trap cleanup EXIT

# ---- runtime ----------------------------------------------------------------------------------
if want runtime; then
    IMAGE=localhost/vadv2-serve:$TAG
    build runtime "$IMAGE" --build-arg BASE_IMAGE="$BASE"
    torch=$(pm run --rm --entrypoint python "$IMAGE" -c \
        "import importlib.util as u; print([m for m in ('torch', 'torchvision', 'ray') if u.find_spec(m)])")
    [ "$torch" = "[]" ] || fail "the runtime image has $torch"
    say "runtime image: no torch ($(pm run --rm --entrypoint pip "$IMAGE" list 2>/dev/null | tail -n +3 | wc -l) Python distributions)"
    pm rm -f vadv2-test-runtime >/dev/null 2>&1 || true
    start=$(date +%s.%N)
    # No systemd timers for the HEALTHCHECK here (--health-interval disable): the loop below runs
    # the image's HEALTHCHECK command itself with `podman healthcheck run`.
    pm run -d --name vadv2-test-runtime --network host --health-interval disable -e VADV2_PORT="$PORT" -e VADV2_GRPC_PORT="$GRPC_PORT" -e VADV2_THRESHOLD_MAX=1 \
        "$IMAGE" >/dev/null 2>>"$WORK/podman.log"
    "${PROBE[@]}" ready "http://127.0.0.1:$PORT/readyz" 120 >/dev/null ||
        fail "runtime not ready: $(pm logs vadv2-test-runtime 2>&1 | tail -5)"
    ready_s=$(python3 -c "import time; print(f'{time.time() - $start:.1f}')")
    say "runtime: podman run to /readyz 200 in $ready_s s"
    healthy=
    for _ in $(seq 30); do
        if pm healthcheck run vadv2-test-runtime >/dev/null 2>&1; then
            healthy=1
            break
        fi
        sleep 1
    done
    [ -n "$healthy" ] || fail "the image's HEALTHCHECK does not pass"
    say "runtime: HEALTHCHECK $(pm inspect --format '{{.State.Health.Status}}' vadv2-test-runtime)"
    pid=$(pm inspect --format '{{.State.Pid}}' vadv2-test-runtime)
    uid=$(awk '/^Uid:/ {print $2}' "/proc/$pid/status")
    user=$(pm exec vadv2-test-runtime id -un)
    [ "$uid" != 0 ] && [ "$user" = vadv2 ] || fail "the service runs as uid $uid ($user)"
    say "runtime: PID 1 is $(tr '\0' ' ' <"/proc/$pid/cmdline")as uid $uid ($user)"
    "${PROBE[@]}" plan "http://127.0.0.1:$PORT" | sed 's/^/test-image: runtime: /' || fail "plan checks"

    # Prometheus with docker/prometheus.yml, its target rewritten to the container on the host network.
    if command -v prometheus >/dev/null && command -v promtool >/dev/null; then
        promtool check config "$ROOT/docker/prometheus.yml" >/dev/null || fail "promtool check config docker/prometheus.yml"
        sed "s/\"vadv2:8000\"/\"127.0.0.1:$PORT\"/" "$ROOT/docker/prometheus.yml" >"$WORK/prometheus.yml"
        grep -q "127.0.0.1:$PORT" "$WORK/prometheus.yml" || fail "no vadv2:8000 target to rewrite in docker/prometheus.yml"
        promtool check config "$WORK/prometheus.yml" >/dev/null || fail "promtool check config $WORK/prometheus.yml"
        say "prometheus: promtool check config passes (docker/prometheus.yml and the localhost copy)"
        rm -rf "$WORK/prom-data"
        prometheus --config.file="$WORK/prometheus.yml" --storage.tsdb.path="$WORK/prom-data" \
            --web.listen-address="127.0.0.1:$PROM_PORT" >"$WORK/prometheus.log" 2>&1 &
        PROM_PID=$!
        PROM=http://127.0.0.1:$PROM_PORT
        "${PROBE[@]}" ready "$PROM/-/ready" 60 >/dev/null || fail "prometheus not ready: $WORK/prometheus.log"
        up=
        for _ in $(seq 60); do
            if curl -fsS "$PROM/api/v1/query?query=up%7Bjob%3D%22vadv2%22%7D%3D%3D1" | grep -q '"value"'; then
                up=1
                break
            fi
            sleep 1
        done
        [ -n "$up" ] || fail "prometheus never scraped the container (up{job=\"vadv2\"} != 1)"
        say "prometheus $(prometheus --version 2>&1 | head -1 | awk '{print $3}'): target 127.0.0.1:$PORT up"
        "${PROBE[@]}" traffic "http://127.0.0.1:$PORT" 20 | sed 's/^/test-image: /' || fail "traffic"
        sleep 7 # one more scrape after the traffic
        "${PROBE[@]}" queries "$ROOT/docker/grafana/dashboards/vadv2.json" "$PROM" ||
            fail "a dashboard query returned no series"
        kill "$PROM_PID"
        wait "$PROM_PID" 2>/dev/null || true
        PROM_PID=
    else
        say "prometheus: skipped (apt-get install prometheus for the scrape and dashboard checks)"
    fi
    stop_clean vadv2-test-runtime "Application shutdown complete"
fi

# ---- ray ---------------------------------------------------------------------------------------
if want ray; then
    RAY_BASE=localhost/vadv2-ray-base:$TAG
    # Ray's image runs as user "ray" (uid 1000) who owns its Python; the same on our Debian base.
    printf 'FROM %s\nRUN useradd --create-home --uid 1000 ray && chown -R ray /opt/python\nUSER ray\nWORKDIR /home/ray\n' \
        "$BASE" | pm build --network host -t "$RAY_BASE" -f - "$WORK" >"$WORK/build-ray-base.log" 2>&1 ||
        fail "ray base: $WORK/build-ray-base.log"
    IMAGE=localhost/vadv2-serve-ray:$TAG
    build ray "$IMAGE" --build-arg RAY_IMAGE="$RAY_BASE"
    pm rm -f vadv2-test-ray >/dev/null 2>&1 || true
    start=$(date +%s.%N)
    # `serve run` shuts Serve down on Ctrl-C (SIGINT); SIGTERM kills it with code 15. Under
    # KubeRay the image has no such process: KubeRay runs `ray start --block` itself.
    pm run -d --name vadv2-test-ray --network host --shm-size=1g --stop-signal SIGINT "$IMAGE" \
        serve run vadv2.service.ray_serve:app_builder num_replicas=1 threads=1 >/dev/null 2>>"$WORK/podman.log"
    "${PROBE[@]}" ready "http://127.0.0.1:$RAY_PORT/readyz" 300 >/dev/null ||
        fail "ray serve not ready: $(pm logs vadv2-test-ray 2>&1 | tail -5)"
    say "ray: podman run to /readyz 200 through Ray's proxy in $(python3 -c "import time; print(f'{time.time() - $start:.1f}')") s"
    "${PROBE[@]}" plan "http://127.0.0.1:$RAY_PORT" | sed 's/^/test-image: ray: /' || fail "ray plan checks"
    say "ray: processes run as $(pm exec vadv2-test-ray id -un)"
    stop_clean vadv2-test-ray
fi

# ---- trainer -----------------------------------------------------------------------------------
if want trainer; then
    IMAGE=localhost/vadv2-train:$TAG
    build trainer "$IMAGE" --build-arg BASE_IMAGE="$BASE"
    pm run --rm --network host "$IMAGE" --help >"$WORK/trainer-help.txt" 2>&1 ||
        fail "vadv2-train --help: $(tail -3 "$WORK/trainer-help.txt")"
    say "trainer: vadv2-train --help: $(head -1 "$WORK/trainer-help.txt")"
    say "trainer: $(pm run --rm --entrypoint python "$IMAGE" -c \
        'import torch, onnx, highway_env; print(f"torch {torch.__version__}, onnx {onnx.__version__}, highway-env imports")') as $(pm run --rm --entrypoint id "$IMAGE" -un)"
fi

say "passed (${TARGETS[*]}) in $((SECONDS - T0)) s"
