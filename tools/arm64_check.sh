#!/usr/bin/env bash
# Check s2m-embedded on arm64 (the Raspberry Pi 4/5 cores) from an x86 Debian/Ubuntu host.
#
#   sudo tools/arm64_check.sh [ROOT]        (default ROOT: /var/tmp/s2m-arm64-bookworm)
#
# Builds (once) an arm64 Debian bookworm root with debootstrap, run through qemu-user-static's
# binfmt handler, then for three NumPy builds -- the PyPI wheel (OpenBLAS) in a venv, Debian's own
# python3-numpy with the reference BLAS (libblas3), and the same with libopenblas0-pthread installed,
# the fix the runtime's warning names -- runs `s2m info --system`, `s2m demo --seconds 5`
# (timed), a torch-free test subset, and compares the demo's poses with the host's (max joint
# difference in metres). QEMU_CPU=cortex-a72 by default (S2M_QEMU_CPU=cortex-a76 for a Pi 5): qemu's
# default `max` model lets OpenBLAS pick SME kernels that qemu emulates ~15x slower.
# Needs root, network to the Debian mirror and PyPI, and: apt-get install debootstrap qemu-user-static binfmt-support
# Not part of the default test run (minutes to build the root, then minutes per NumPy build).
set -euo pipefail

ROOT=${1:-/var/tmp/s2m-arm64-bookworm}
CPU=${S2M_QEMU_CPU:-cortex-a72}
MIRROR=${S2M_DEBIAN_MIRROR:-http://deb.debian.org/debian}
SECONDS_DEMO=${S2M_DEMO_SECONDS:-5}
TESTS=${S2M_ARM64_TESTS:-tests/test_kernels.py tests/test_protocol.py tests/test_ring.py tests/test_workers.py tests/test_crew.py}
REPO=$(cd "$(dirname "$0")/.." && pwd)
HOST_PY=${S2M_HOST_PYTHON:-python3}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

say() { printf '\n== %s\n' "$*"; }
need() { command -v "$1" >/dev/null || { echo "arm64_check: $1 missing; apt-get install -y $2" >&2; exit 2; }; }
[ "$(id -u)" = 0 ] || { echo "arm64_check: needs root (debootstrap, chroot); run with sudo" >&2; exit 2; }
need debootstrap debootstrap
need qemu-aarch64-static qemu-user-static
if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
    mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc || true
    update-binfmts --enable qemu-aarch64 2>/dev/null || true
    [ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || {
        echo "arm64_check: no binfmt handler for aarch64; apt-get install -y binfmt-support qemu-user-static" >&2; exit 2; }
fi

if [ ! -x "$ROOT/usr/bin/python3" ] || [ ! -e "$ROOT/.s2m-ready" ]; then
    say "debootstrap arm64 bookworm into $ROOT ($MIRROR)"
    mkdir -p "$ROOT"
    debootstrap --arch=arm64 --variant=minbase \
        --include=python3,python3-venv,python3-pip,python3-numpy,python3-pytest,python3-serial,ca-certificates \
        bookworm "$ROOT" "$MIRROR"
    touch "$ROOT/.s2m-ready"
fi
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
# The host's CA bundle (a proxy's own CA, if the host trusts one) so pip inside reaches PyPI too.
HOST_CA=${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}
[ -f "$HOST_CA" ] && cp "$HOST_CA" "$ROOT/etc/ssl/certs/s2m-host-ca.crt"
mountpoint -q "$ROOT/proc" || mount -t proc proc "$ROOT/proc"
mountpoint -q "$ROOT/dev/shm" || { mkdir -p "$ROOT/dev/shm"; mount -t tmpfs shm "$ROOT/dev/shm"; }
trap 'umount "$ROOT/dev/shm" "$ROOT/proc" 2>/dev/null || true; rm -rf "$WORK"' EXIT

say "copy the working tree into $ROOT/s2m"
rm -rf "$ROOT/s2m"; mkdir -p "$ROOT/s2m"
(cd "$REPO" && git ls-files -co --exclude-standard -z | tar --null -T - -cf -) | tar -xf - -C "$ROOT/s2m"

in_root() { chroot "$ROOT" /usr/bin/env -i HOME=/root PATH=/usr/local/bin:/usr/bin:/bin QEMU_CPU="$CPU" \
    PYTHONPATH=/s2m S2M_THREADS="${S2M_THREADS:-}" S2M_TEST_SLOWDOWN="${S2M_TEST_SLOWDOWN:-10}" LANG=C.UTF-8 PIP_CERT=/etc/ssl/certs/s2m-host-ca.crt bash -c "cd /s2m && $*"; }

if [ ! -x "$ROOT/opt/wheel/bin/python" ]; then
    say "venv with NumPy's PyPI wheel"
    in_root "python3 -m venv /opt/wheel && /opt/wheel/bin/pip install -q numpy pytest pyserial smbus2" \
        || { rm -rf "$ROOT/opt/wheel"; echo "arm64_check: pip in the root could not install NumPy's wheel" >&2; exit 1; }
fi
[ -e "$ROOT/usr/lib/python3/dist-packages/smbus2" ] || in_root "python3 -m pip install -q --break-system-packages --no-deps smbus2 >/dev/null 2>&1 || true"

say "host reference: s2m demo --seconds $SECONDS_DEMO"
(cd "$REPO" && PYTHONPATH="$REPO" "$HOST_PY" -m s2m_embedded.cli demo --seconds "$SECONDS_DEMO" -o "$WORK/host" | tail -3)

# Debian's numpy with OpenBLAS: the fix the warning names (libopenblas0-pthread takes over
# libblas.so.3 through Debian's alternatives); the reference BLAS is put back for the debian run.
BLAS_ALT=libblas.so.3-aarch64-linux-gnu
LAPACK_ALT=liblapack.so.3-aarch64-linux-gnu
LIB=/usr/lib/aarch64-linux-gnu
# NumPy links both: the reference LAPACK would not pull OpenBLAS in, OpenBLAS's LAPACK would
use_reference="update-alternatives --quiet --set $BLAS_ALT $LIB/blas/libblas.so.3 && update-alternatives --quiet --set $LAPACK_ALT $LIB/lapack/liblapack.so.3"
use_openblas="update-alternatives --quiet --set $BLAS_ALT $LIB/openblas-pthread/libblas.so.3 && update-alternatives --quiet --set $LAPACK_ALT $LIB/openblas-pthread/liblapack.so.3"
if [ ! -e "$ROOT/usr/lib/aarch64-linux-gnu/openblas-pthread/libblas.so.3" ]; then
    say "libopenblas0-pthread into the root (apt)"
    in_root "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libopenblas0-pthread >/dev/null" \
        || echo "arm64_check: apt could not install libopenblas0-pthread; the debian-openblas run is left out" >&2
fi

status=0
for build in wheel debian debian-openblas; do
    case $build in
        wheel) py=/opt/wheel/bin/python ;;
        debian) py=/usr/bin/python3
                in_root "$use_reference" || { echo "arm64_check: could not put the reference BLAS back" >&2; status=1; } ;;
        debian-openblas) py=/usr/bin/python3
                [ -e "$ROOT$LIB/openblas-pthread/libblas.so.3" ] || continue
                in_root "$use_openblas" || { status=1; continue; } ;;
    esac
    say "arm64 ($CPU), NumPy $build: $py"
    in_root "$py -c 'import numpy; print(\"numpy\", numpy.__version__)'; $py -m s2m_embedded.cli info --system" || status=1
    start=$(date +%s.%N)
    in_root "$py -m s2m_embedded.cli demo --seconds $SECONDS_DEMO -o /tmp/demo-$build | tail -4" || status=1
    echo "demo wall time under qemu: $(echo "$(date +%s.%N) - $start" | bc) s"
    rm -rf "$WORK/$build"; cp -r "$ROOT/tmp/demo-$build" "$WORK/$build" 2>/dev/null || status=1
    "$HOST_PY" - "$WORK/host/demo.npz" "$WORK/$build/demo.npz" <<'PY' || status=1
import sys
import numpy as np
a, b = (np.load(p)["global_joints"] for p in sys.argv[1:3])
if a.shape != b.shape:
    sys.exit(f"pose shapes differ: host {a.shape}, arm64 {b.shape}")
print(f"arm64 against host: max joint difference {np.abs(a - b).max():.3g} m over {a.shape[0]} frames")
PY
    in_root "timeout 1800 $py -m pytest -q -rfE -p no:cacheprovider $TESTS 2>&1 | tail -25" || status=1
done
in_root "$use_reference" 2>/dev/null || true
exit $status
