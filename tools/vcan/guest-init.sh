#!/bin/busybox sh
# /init of the vcan test VM (runs as PID 1 from the initramfs that
# tools/vcan/test-vcan.sh builds; see docs/vcan.md).
#
# It loads the CAN and 9p modules, mounts the host's / read-only (9p tag
# "host") and the job folder writable (9p tag "job"), creates the vcan
# interface, chroots into the host root, runs the vcan pytest selection with
# the repo's venv python and writes pytest's exit status to /job/rc.
# The job itself (repo path, python, pytest args, budget) comes from
# /job/job.env, written by the host, so this initramfs does not depend on the
# repo's location.

/bin/busybox mkdir -p /bin /proc /sys /dev /newroot /job
/bin/busybox --install -s /bin
export PATH=/bin

NEWROOT=/newroot
P9OPTS=trans=virtio,version=9p2000.L,msize=512000

say() { echo "vcan-vm: $*"; }

uptime_s() { cut -d' ' -f1 /proc/uptime; }

# Report the status on every channel we have, then power off. /job/rc is the
# main one; isa-debug-exit (port 0xf4) makes qemu exit with (rc << 1) | 1 in
# case the job share is not mounted.
finish() {
    rc=$1
    if grep -q " /job 9p " /proc/mounts; then
        echo "$rc" > /job/rc.tmp && mv /job/rc.tmp /job/rc
    fi
    sync
    if [ -c /dev/port ]; then
        byte=$(printf '\\%03o' "$((rc & 255))")
        printf "$byte" | dd of=/dev/port bs=1 seek=244 count=1 2>/dev/null
    fi
    poweroff -f
    sleep 5
    echo o > /proc/sysrq-trigger
}

fail() {
    say "ERROR: $*"
    finish "${2:-90}"
}

mount -t proc proc /proc || fail "cannot mount /proc"
mount -t sysfs sysfs /sys || fail "cannot mount /sys"
mount -t devtmpfs devtmpfs /dev || fail "cannot mount /dev"
say "kernel $(uname -r) up after $(uptime_s) s"

# Modules in dependency order (computed on the host with modprobe --show-depends).
while read -r ko; do
    [ -n "$ko" ] || continue
    insmod "/lib/modules/$ko" || fail "insmod $ko failed (see dmesg above)"
done < /modules.order

mount -t 9p -o "$P9OPTS" job /job || fail "cannot mount the job share (9p tag job)"
mount -t 9p -o "$P9OPTS,ro,cache=loose" host "$NEWROOT" || fail "cannot mount the host root (9p tag host)"
[ -r /job/job.env ] || fail "the host wrote no /job/job.env"
# shellcheck disable=SC1091
. /job/job.env
for var in REPO PY VCAN JOB_DIR BUDGET SLACK; do
    eval "val=\${$var:-}"
    [ -n "$val" ] || fail "job.env does not set $var"
done

# vcan0 and receive buffers big enough that a burst is not dropped silently
# (the default rmem caps a socket at about 555 frames).
ip link add dev "$VCAN" type vcan || fail "cannot create $VCAN (ip link add ... type vcan)"
ip link set up "$VCAN" || fail "cannot bring $VCAN up"
echo 8388608 > /proc/sys/net/core/rmem_max
echo 4194304 > /proc/sys/net/core/rmem_default
say "$VCAN is up after $(uptime_s) s"
# Loopback: cross-process tests talk TCP on 127.0.0.1 beside the bus (the participant link of
# hicdev emulate --instructions); PID 1 of an initramfs starts with lo down.
ip link set up lo || fail "cannot bring lo up"

# The chroot's kernel filesystems and the writable places: / is the host's
# root, read-only, so /tmp, /run, /var/tmp and /dev/shm are tmpfs here.
mount -t proc proc "$NEWROOT/proc" || fail "cannot mount proc in the chroot"
mount -t sysfs sysfs "$NEWROOT/sys" || fail "cannot mount sysfs in the chroot"
mount -t devtmpfs devtmpfs "$NEWROOT/dev" || fail "cannot mount /dev in the chroot"
mkdir -p "$NEWROOT/dev/pts" "$NEWROOT/dev/shm"
mount -t devpts devpts "$NEWROOT/dev/pts" || fail "cannot mount devpts in the chroot"
# A tmpfs over a folder that holds the checkout would hide it (CI may clone
# under /tmp): such a folder stays the host's, read-only, and TMPDIR points
# into /run instead.
SCRATCH=
for dir in /tmp /run /var/tmp /dev/shm; do
    case "$REPO/" in
        "$dir"/*) say "not mounting a tmpfs on $dir: it holds $REPO"; continue ;;
    esac
    mount -t tmpfs -o mode=1777,size=256m tmpfs "$NEWROOT$dir" || fail "cannot mount tmpfs on $dir"
    [ -n "$SCRATCH" ] || SCRATCH=$dir
done
[ -n "$SCRATCH" ] || fail "no writable tmpfs for TMPDIR (the checkout $REPO lies under all of them)"
[ "$SCRATCH" = /tmp ] || { SCRATCH=$SCRATCH/hicdev-tmp; mkdir -p "$NEWROOT$SCRATCH"; chmod 1777 "$NEWROOT$SCRATCH"; }
# The job folder at its host path, so anything written there reaches the host.
mkdir -p "$NEWROOT$JOB_DIR" 2>/dev/null  # exists unless it lies under a tmpfs above
mount -o bind /job "$NEWROOT$JOB_DIR" || fail "cannot bind the job share to $JOB_DIR"

in_root() {
    chroot "$NEWROOT" /usr/bin/env -i \
        PATH="${PY%/*}:/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin" \
        HOME="$SCRATCH" TMPDIR="$SCRATCH" PY_COLORS=0 MPLCONFIGDIR="$SCRATCH/matplotlib" LANG=C.UTF-8 \
        PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
        HICDEV_TIME_SLACK="$SLACK" HICDEV_VCAN="$VCAN" HICDEV_IN_VCAN_VM=1 \
        "$@"
}

# The venv's python is a symlink into the host's pyenv: it must resolve and
# run inside the chroot, or nothing below can work.
# (Only start-up here: pytest's own import errors are clear enough.)
in_root "$PY" -c 'import sys' \
    || fail "$PY does not run inside the chroot (does its symlink target exist on the host root?)"

say "running pytest in $REPO after $(uptime_s) s (budget ${BUDGET} s, HICDEV_TIME_SLACK=$SLACK)"
echo "pytest_start $(uptime_s)" > /job/timings
eval "set -- $PYTEST_ARGS"
# The guest budget is below the host's, so a hung test still ends with a
# clear message and the console, rather than qemu being killed.
in_root /usr/bin/timeout -k 10 "$BUDGET" /bin/sh -c 'cd "$1" && shift && exec "$@"' sh "$REPO" \
    "$PY" -m pytest "$@"
rc=$?
echo "pytest_end $(uptime_s)" >> /job/timings
[ "$rc" = 124 ] && { echo; say "ERROR: pytest did not finish within ${BUDGET} s in the VM; killed"; }
say "pytest exit status $rc after $(uptime_s) s"
finish "$rc"
