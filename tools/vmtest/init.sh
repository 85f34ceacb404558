#!/bin/busybox sh
# PID 1 of the candiag test VM (see tools/vmtest/README.md). Runs from the
# initramfs that tools/vmtest/run.py builds: busybox, the kernel modules listed
# in /lib/modules/load-order, and this script.
#
# It loads the modules, mounts the host's root (9p tag "hostroot", read-only)
# on /newroot and the run's results directory (9p tag "results", writable) on
# /results, reads /results/job.conf (written by run.py), creates vcan0, chroots
# into the host root and runs /results/job.sh there with its output on the
# console and in /results/output. The exit status goes to /results/status,
# then the guest powers off. Any failure on the way is written to
# /results/guest-error and to the console, and the guest powers off too.

/bin/busybox --install -s /bin
export PATH=/bin:/sbin:/usr/bin:/usr/sbin
export HOME=/

say() { echo "vmtest-guest: $*"; }

poweroff_now() {
    sync
    echo o >/proc/sysrq-trigger
    sleep 30   # the power-off is asynchronous; never fall out of PID 1
}

fail() {
    say "FAILED: $*"
    [ -d /results/. ] && echo "$*" >/results/guest-error 2>/dev/null
    poweroff_now
}

mount -t proc proc /proc || fail "mount proc"
mount -t sysfs sysfs /sys || fail "mount sysfs"
mount -t devtmpfs devtmpfs /dev || fail "mount devtmpfs"

while read -r mod; do
    [ -n "$mod" ] || continue
    insmod "/lib/modules/$mod.ko" || fail "insmod $mod"
done </lib/modules/load-order

mkdir -p /newroot /results
# The results share first, so that later failures can be reported in it.
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 results /results \
    || fail "mount the 9p share 'results'"
[ -f /results/job.conf ] || fail "no job.conf in the results share"
. /results/job.conf

mount -t 9p -o "trans=virtio,version=9p2000.L,msize=262144,ro,$VM_HOSTROOT_CACHE" \
    hostroot /newroot || fail "mount the 9p share 'hostroot'"

mount --bind /proc /newroot/proc || fail "bind /proc"
mount --bind /sys /newroot/sys || fail "bind /sys"
mount --bind /dev /newroot/dev || fail "bind /dev"
mkdir -p /newroot/dev/shm /newroot/dev/pts
mount -t tmpfs -o mode=1777 shm /newroot/dev/shm || fail "mount /dev/shm"
mount -t devpts devpts /newroot/dev/pts || fail "mount /dev/pts"
if [ "$VM_TMPFS_TMP" = 1 ]; then
    # Hides the host's /tmp in the guest; run.py sets this only when neither the
    # project nor its Python lives under /tmp.
    mount -t tmpfs -o mode=1777 tmp /newroot/tmp || fail "mount tmpfs on /tmp"
fi
mkdir -p "/newroot$VM_RESULTS" 2>/dev/null
mount --bind /results "/newroot$VM_RESULTS" || fail "bind the results share on $VM_RESULTS"

# The host's iproute2 when the host root has it, else busybox's ip.
if chroot /newroot ip -V >/dev/null 2>&1; then
    ip() { chroot /newroot ip "$@"; }
fi
hostname candiag-vm
ip link set lo up || fail "ip link set lo up"
for dev in $VM_VCAN; do
    ip link add dev "$dev" type vcan || fail "ip link add dev $dev type vcan"
    ip link set "$dev" up || fail "ip link set $dev up"
done

echo "@@vmtest: job start@@"
{
    chroot /newroot /bin/sh "$VM_RESULTS/job.sh" 2>&1
    echo $? >/results/status.tmp && mv /results/status.tmp /results/status
} | tee /results/output
echo "@@vmtest: job end@@"

umount "/newroot$VM_RESULTS" 2>/dev/null
umount /results 2>/dev/null
poweroff_now
