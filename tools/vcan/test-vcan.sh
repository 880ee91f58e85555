#!/usr/bin/env bash
# make test-vcan: run the vcan test selection (pytest -m vcan) over real SocketCAN.
#
# - On a machine where vcan0 already works (a lab PC) it runs the selection
#   directly, no VM.
# - Otherwise, on Debian, it installs qemu/busybox/kmod/can-utils, fetches the
#   stock Debian kernel (which has vcan), builds a small initramfs, boots it
#   under qemu TCG with the host's / shared read-only over 9p, creates vcan0
#   inside and runs the same selection there (tools/vcan/guest-init.sh).
#
# Extra arguments are passed to pytest. Exit status: pytest's (5, no tests
# collected, is a failure); 2 for a setup error; 124 when a step timed out.
# Everything is cached under .cache/vcan-vm/, so a re-run only boots.
# See docs/vcan.md for the knobs (HICDEV_VCAN_*) and the timings.

set -uo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd -P)
VENV_PY=$REPO/.venv/bin/python
GUEST_INIT=$REPO/tools/vcan/guest-init.sh
export HICDEV_VCAN=${HICDEV_VCAN:-vcan0}   # tests/conftest.py reads it too
VCAN=$HICDEV_VCAN
CACHE=${HICDEV_VCAN_CACHE:-$REPO/.cache/vcan-vm}
LEG_BUDGET=${HICDEV_VCAN_LEG_BUDGET:-1800}  # whole leg, seconds (CI allows 90 min in all)
VM_BUDGET=${HICDEV_VCAN_VM_BUDGET:-1500}    # qemu start to poweroff, seconds
SLACK=${HICDEV_VCAN_SLACK:-20}              # HICDEV_TIME_SLACK inside the VM (TCG is ~16x slower)
SMP=${HICDEV_VCAN_SMP:-2}
MEM=${HICDEV_VCAN_MEM:-1024}
PACKAGES=(qemu-system-x86 busybox-static kmod can-utils)
# What the guest needs; modprobe --show-depends gives the load order.
MODULES=(virtio_pci 9pnet_virtio 9p vcan can-raw can-bcm can-gw can-isotp)
# No path: pyproject's testpaths (tests/) applies, and a path given as an
# extra argument narrows the run instead of adding to it.
PYTEST_ARGS=(-m vcan -q -rs)

START=$SECONDS
TIMINGS=()
PHASE=""
PHASE_T0=0
QEMU_PID=""
JOB=""

say() { echo "test-vcan: $*"; }

print_timings() {
    [ ${#TIMINGS[@]} -gt 0 ] || return 0
    local IFS=";"
    say "phase timings: ${TIMINGS[*]}; total $((SECONDS - START)) s" | sed 's/;/; /g'

}

die() {  # die MESSAGE [STATUS]
    [ -n "$PHASE" ] && phase_end
    say "ERROR: $1"
    print_timings
    exit "${2:-2}"
}

phase_begin() { PHASE=$1; PHASE_T0=$(date +%s.%N); say "== $1"; }

phase_end() {
    local t1
    t1=$(date +%s.%N)
    TIMINGS+=("$PHASE $(awk -v a="$PHASE_T0" -v b="$t1" 'BEGIN{printf "%.1f s", b - a}')")
    PHASE=""
}

# LIMIT = seconds a step may take: its own limit, capped by what is left of the leg.
step_budget() {
    local want=$1 left=$((LEG_BUDGET - (SECONDS - START)))
    [ "$left" -gt 10 ] || die "the leg budget of ${LEG_BUDGET} s is spent" 124
    LIMIT=$((want < left ? want : left))
}

# run_step SECONDS WHAT CMD...: run CMD under a hard timeout, naming WHAT on failure.
run_step() {
    local what=$2 rc
    step_budget "$1"; shift 2
    timeout -k 10 "$LIMIT" "$@"
    rc=$?
    [ "$rc" -eq 124 ] && say "ERROR: $what did not finish within ${LIMIT} s"
    return "$rc"
}

cleanup() {
    if [ -n "$QEMU_PID" ] && kill -0 "$QEMU_PID" 2>/dev/null; then
        say "stopping the VM (pid $QEMU_PID)"
        kill -TERM "$QEMU_PID" 2>/dev/null
        wait "$QEMU_PID" 2>/dev/null
    fi
    if [ -n "$JOB" ] && [ -d "$JOB" ]; then
        [ -f "$JOB/console.log" ] && cp -f "$JOB/console.log" "$CACHE/last-console.log"
        rm -rf "$JOB"
    fi
}
trap cleanup EXIT
trap 'die "interrupted" 130' INT TERM

# pytest's exit status, told plainly; 5 (nothing collected) is a failure here.
report_pytest() {
    local rc=$1 where=$2
    case "$rc" in
        0) say "vcan selection passed ($where)" ;;
        5) say "ERROR: pytest collected no tests for -m vcan ($where): the vcan selection is empty, which is a failure" ;;
        124) say "ERROR: pytest did not finish in its time budget ($where; HICDEV_VCAN_VM_BUDGET raises it)" ;;
        *) say "ERROR: vcan selection failed with pytest exit status $rc ($where)" ;;
    esac
    print_timings
    exit "$rc"
}

# --- is vcan usable right here? ---------------------------------------------
[ -x "$VENV_PY" ] || die "$VENV_PY is missing: run 'make test-vcan' (it creates .venv) or 'make test' first"

vcan_works_here() {
    timeout 30 "$VENV_PY" - "$VCAN" <<'EOF' >/dev/null 2>&1
import socket, sys
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
s.bind((sys.argv[1],))
EOF
}

if [ "${HICDEV_VCAN_FORCE_VM:-0}" != 1 ] && vcan_works_here; then
    phase_begin "pytest on this machine's $VCAN (no VM)"
    cd "$REPO" || die "cannot cd to $REPO"
    run_step "$VM_BUDGET" "pytest" "$VENV_PY" -m pytest "${PYTEST_ARGS[@]}" "$@"
    rc=$?
    phase_end
    report_pytest "$rc" "directly on $VCAN"
fi

say "$VCAN is not usable on this machine (kernel $(uname -r)); running the vcan selection in a qemu VM"
say "(on a lab PC: modprobe vcan; ip link add dev $VCAN type vcan; ip link set up $VCAN — see docs/vcan.md)"
for tool in apt-get apt-cache dpkg; do
    command -v "$tool" >/dev/null || die "$VCAN is missing and this is not Debian ($tool not found): create $VCAN (docs/vcan.md) or run on Debian"
done
[ "$(uname -m)" = x86_64 ] || die "the VM path needs an x86_64 host (this is $(uname -m))"

SUDO=()
APT_SANDBOX=()
[ "$(id -u)" -eq 0 ] && APT_SANDBOX=(-o APT::Sandbox::User=root)   # else apt warns about _apt
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null && sudo -n true 2>/dev/null; then SUDO=(sudo -n); fi
fi

mkdir -p "$CACHE" || die "cannot create the cache folder $CACHE"
exec 9>"$CACHE/setup.lock" || die "cannot open $CACHE/setup.lock"

# --- packages ------------------------------------------------------------------
phase_begin "packages (${PACKAGES[*]})"

busybox_is_static() { [ -x /bin/busybox ] && ! ldd /bin/busybox >/dev/null 2>&1; }
have_packages() {
    command -v qemu-system-x86_64 >/dev/null && busybox_is_static \
        && [ -x /sbin/depmod ] && [ -x /sbin/modprobe ] \
        && command -v candump >/dev/null && command -v cansend >/dev/null
}

apt_update() {
    say "apt-get update"
    run_step 240 "apt-get update" "${SUDO[@]}" apt-get update -q \
        || die "apt-get update failed (network or mirror?)"
}

if have_packages; then
    say "already installed"
else
    if [ "$(id -u)" -ne 0 ] && [ ${#SUDO[@]} -eq 0 ]; then
        die "need root (or passwordless sudo) to install: apt-get install ${PACKAGES[*]}"
    fi
    apt_install() {
        run_step 300 "apt-get install" "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive \
            apt-get install -y -q --no-install-recommends -o DPkg::Lock::Timeout=60 "${PACKAGES[@]}"
    }
    if ! apt_install; then
        say "apt-get install failed; refreshing the package lists and retrying"
        apt_update
        apt_install || die "apt-get install ${PACKAGES[*]} failed (see apt's message above)"
    fi
    have_packages || die "after installing ${PACKAGES[*]}: qemu-system-x86_64, a static /bin/busybox, /sbin/modprobe, candump or cansend is still missing"
fi
phase_end

# --- kernel ----------------------------------------------------------------
phase_begin "kernel"
step_budget 300
flock -w "$LIMIT" 9 || die "another test-vcan holds $CACHE/setup.lock"

kernel_package() {
    apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9]/ { print $2; exit }'
}
KPKG=$(kernel_package)
if [ -z "$KPKG" ]; then
    apt_update
    KPKG=$(kernel_package)
    [ -n "$KPKG" ] || die "apt-cache depends linux-image-amd64 names no versioned linux-image-* package"
fi
KDIR=$CACHE/kernel/$KPKG

fetch_kernel() {
    local tmp deb root kver line ko
    tmp=$(mktemp -d "$CACHE/kernel-tmp.XXXXXX") || die "cannot make a temporary folder in $CACHE"
    say "downloading $KPKG"
    if ! (cd "$tmp" && run_step 300 "apt-get download $KPKG" apt-get download -q "${APT_SANDBOX[@]}" "$KPKG"); then
        apt_update   # the lists name a version the mirror no longer has
        KPKG=$(kernel_package); KDIR=$CACHE/kernel/$KPKG
        (cd "$tmp" && run_step 300 "apt-get download $KPKG" apt-get download -q "${APT_SANDBOX[@]}" "$KPKG") \
            || die "apt-get download $KPKG failed"
    fi
    deb=$(ls "$tmp"/*.deb 2>/dev/null | head -n 1)
    [ -n "$deb" ] || die "apt-get download $KPKG produced no .deb"
    root=$tmp/root
    run_step 120 "dpkg -x" dpkg -x "$deb" "$root" || die "dpkg -x $deb failed"
    kver=$(ls "$root/boot" 2>/dev/null | sed -n 's/^vmlinuz-//p' | head -n 1)
    [ -n "$kver" ] || die "$KPKG has no /boot/vmlinuz-*"
    [ -d "$root/lib/modules/$kver" ] || die "$KPKG has no /lib/modules/$kver"
    /sbin/depmod -b "$root" "$kver" || die "depmod -b $root $kver failed"
    rm -rf "$tmp/out" && mkdir -p "$tmp/out/modules"
    : > "$tmp/out/modules.order"
    # "insmod /path/x.ko" lines in load order; "builtin x" needs nothing.
    /sbin/modprobe -d "$root" -S "$kver" -a --show-depends "${MODULES[@]}" > "$tmp/deps" \
        || die "modprobe --show-depends ${MODULES[*]} failed for $kver: $KPKG lacks one of them"
    while read -r line; do
        case "$line" in insmod\ *) ;; *) continue ;; esac
        ko=${line#insmod }; ko=${ko%% *}
        local name
        name=$(basename "$ko"); name=${name%.xz}; name=${name%.zst}
        grep -qx "$name" "$tmp/out/modules.order" && continue
        case "$ko" in
            *.xz) xz -dc "$ko" > "$tmp/out/modules/$name" || die "cannot decompress $ko" ;;
            *.zst) zstd -qdc "$ko" > "$tmp/out/modules/$name" || die "cannot decompress $ko" ;;
            *) cp "$ko" "$tmp/out/modules/$name" || die "cannot copy $ko" ;;
        esac
        echo "$name" >> "$tmp/out/modules.order"
    done < "$tmp/deps"
    grep -qx vcan.ko "$tmp/out/modules.order" || die "$KPKG: vcan is neither a module nor listed (got: $(tr '\n' ' ' < "$tmp/out/modules.order"))"
    cp "$root/boot/vmlinuz-$kver" "$tmp/out/vmlinuz" || die "cannot copy the kernel image"
    echo "$kver" > "$tmp/out/kver"
    rm -rf "$KDIR" && mkdir -p "$(dirname "$KDIR")" && mv "$tmp/out" "$KDIR" || die "cannot store the kernel in $KDIR"
    rm -rf "$tmp"
    # Older kernels and their initramfs are no longer needed.
    find "$CACHE/kernel" -mindepth 1 -maxdepth 1 ! -name "$KPKG" -exec rm -rf {} +
}

if [ -f "$KDIR/kver" ] && [ -f "$KDIR/vmlinuz" ]; then
    say "cached: $KPKG ($(cat "$KDIR/kver"))"
else
    rm -rf "$CACHE"/kernel-tmp.*
    fetch_kernel
    say "fetched $KPKG ($(cat "$KDIR/kver")), modules: $(tr '\n' ' ' < "$KDIR/modules.order")"
fi
phase_end

# --- initramfs -------------------------------------------------------------
phase_begin "initramfs"
INITRD=$CACHE/initramfs.gz
INITRD_KEY=$( { cat "$GUEST_INIT" "$KDIR/modules.order" "$KDIR/kver"; sha256sum /bin/busybox; } | sha256sum | cut -d' ' -f1)
if [ -f "$INITRD" ] && [ "$(cat "$CACHE/initramfs.key" 2>/dev/null)" = "$INITRD_KEY" ]; then
    say "cached"
else
    stage=$(mktemp -d "$CACHE/initramfs-tmp.XXXXXX") || die "cannot make a staging folder"
    mkdir -p "$stage/bin" "$stage/dev" "$stage/lib/modules" || die "cannot fill $stage"
    cp /bin/busybox "$stage/bin/busybox" && cp "$GUEST_INIT" "$stage/init" && chmod 755 "$stage/init" \
        && cp "$KDIR"/modules/*.ko "$stage/lib/modules/" && cp "$KDIR/modules.order" "$stage/modules.order" \
        || die "cannot fill the initramfs staging folder $stage"
    [ "$(id -u)" -eq 0 ] && mknod -m 600 "$stage/dev/console" c 5 1
    (cd "$stage" && find . | sort | /bin/busybox cpio -o -H newc 2>/dev/null | gzip -9 > "$INITRD.tmp") \
        || die "cannot pack the initramfs (busybox cpio | gzip)"
    mv "$INITRD.tmp" "$INITRD" && echo "$INITRD_KEY" > "$CACHE/initramfs.key" || die "cannot store $INITRD"
    rm -rf "$stage"
    say "built $(du -h "$INITRD" | cut -f1)"
fi
flock -u 9
phase_end

# --- the VM ----------------------------------------------------------------
phase_begin "check the venv"
# / is shared as-is, so the venv's python (a symlink into pyenv) resolves in
# the guest exactly when it resolves here; the guest checks it again.
real_py=$(readlink -f "$VENV_PY")
[ -x "$real_py" ] || die "$VENV_PY points to $real_py, which does not exist"
run_step 120 "the venv check" "$VENV_PY" -c 'import can, pytest, hicdev' \
    || die "$VENV_PY cannot import can, pytest and hicdev: run make test-vcan (it installs them)"
phase_end

# Job folders of runs that were killed outright (SIGKILL) are stale after a day.
find "$CACHE/jobs" -mindepth 1 -maxdepth 1 -mmin +1440 -exec rm -rf {} + 2>/dev/null
mkdir -p "$CACHE/jobs" && JOB=$(mktemp -d "$CACHE/jobs/run.XXXXXX") || die "cannot make a job folder in $CACHE/jobs"
step_budget "$VM_BUDGET"; vm_limit=$LIMIT
guest_budget=$((vm_limit - 40))    # boot and poweroff take seconds; leave room under load
[ "$guest_budget" -ge 20 ] || die "only ${vm_limit} s left for the VM: not enough to boot and test" 124

quote() { local s=${1//\'/\'\\\'\'}; printf "'%s'" "$s"; }   # POSIX sh single quotes
{
    echo "REPO=$(quote "$REPO")"
    echo "PY=$(quote "$VENV_PY")"
    echo "VCAN=$(quote "$VCAN")"
    echo "JOB_DIR=$(quote "$JOB")"
    echo "BUDGET=$guest_budget"
    echo "SLACK=$(quote "$SLACK")"
    args=""
    for a in "${PYTEST_ARGS[@]}" -p no:cacheprovider "$@"; do args="$args $(quote "$a")"; done
    echo "PYTEST_ARGS=$(quote "$args")"
} > "$JOB/job.env" || die "cannot write $JOB/job.env"

phase_begin "VM: boot, pytest, poweroff (limit ${vm_limit} s)"
say "console of the VM follows (kernel $(cat "$KDIR/kver"), TCG, ${SMP} vCPUs)"
timeout -k 10 "$vm_limit" qemu-system-x86_64 \
    -accel tcg,thread=multi -cpu max -smp "$SMP" -m "$MEM" \
    -nodefaults -no-user-config -display none -serial stdio -no-reboot \
    -kernel "$KDIR/vmlinuz" -initrd "$INITRD" \
    -append "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init" \
    -virtfs local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap \
    -virtfs "local,path=$JOB,mount_tag=job,security_model=none,multidevs=remap" \
    -device isa-debug-exit,iobase=0xf4,iosize=0x04 \
    </dev/null > >(tr -d '\r' | tee "$JOB/console.log") 2>&1 &
QEMU_PID=$!
wait "$QEMU_PID"
qemu_rc=$?
QEMU_PID=""
wait   # let tee flush the console
phase_end

if [ -f "$JOB/timings" ]; then
    t_start=$(awk '$1 == "pytest_start" { print $2 }' "$JOB/timings")
    t_end=$(awk '$1 == "pytest_end" { print $2 }' "$JOB/timings")
    [ -n "$t_start" ] && TIMINGS+=("of which guest boot to pytest start ${t_start} s")
    [ -n "$t_end" ] && TIMINGS+=("guest pytest $(awk -v a="$t_start" -v b="$t_end" 'BEGIN{printf "%.1f", b - a}') s")
fi

if [ -f "$JOB/rc" ]; then
    rc=$(cat "$JOB/rc")
elif [ "$qemu_rc" -eq 124 ] || [ "$qemu_rc" -eq 137 ]; then
    die "the VM did not finish within ${vm_limit} s and was killed (console above)" 124
elif [ $((qemu_rc & 1)) -eq 1 ] && [ "$qemu_rc" -gt 1 ]; then
    rc=$(((qemu_rc - 1) / 2))   # isa-debug-exit: (status << 1) | 1
    say "the guest left no $JOB/rc; its debug-exit status is $rc"
else
    die "the VM ended (qemu status $qemu_rc) without reporting a pytest status (console above)"
fi
[[ "$rc" =~ ^[0-9]+$ ]] || die "the guest wrote a malformed status '$rc' to $JOB/rc"

summary=$(grep -E '^(=+ )?[0-9]+ [a-z]+.* in [0-9.]+s' "$JOB/console.log" | tail -n 1)
[ -n "$summary" ] && say "pytest summary in the VM: ${summary//=/}"
# In the VM vcan0 exists: a skipped vcan test means something is wrong.
if [ "$rc" -eq 0 ] && [[ "$summary" == *skipped* ]] && [ "${HICDEV_VCAN_ALLOW_SKIPS:-0}" != 1 ]; then
    say "ERROR: tests were skipped inside the VM, where $VCAN and can-utils exist (reasons above; HICDEV_VCAN_ALLOW_SKIPS=1 accepts this)"
    rc=1
fi
report_pytest "$rc" "in the qemu VM"
