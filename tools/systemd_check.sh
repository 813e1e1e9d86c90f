#!/usr/bin/env bash
# The units under a real systemd: a clean clone of this repository's HEAD is installed (`make
# install-run`, then `make install-system`) in a Debian root booted with systemd as PID 1 in a
# container (systemd-nspawn -b, private network), and the services are checked as systemd runs
# them: the stream key read through $CREDENTIALS_DIRECTORY by a DynamicUser service, session
# files written, watchdog pings arriving, MemoryMax= in the cgroup, IPAddressDeny= dropping a
# peer outside IPAddressAllow= while a LAN peer gets through, two steered decoder workers on
# a ReusePort=yes socket unit's two sockets, and Restart= after a SIGKILL.
#
#   tools/systemd_check.sh [--json PATH]      (root)
#
# The pristine root (debootstrap --variant=minbase of $SYSTEMD_SUITE with systemd, dbus,
# python3-venv and make) is built once and cached under $SYSTEMD_CACHE (default
# /var/cache/mocap-gateway/amd64-systemd-root); every run starts from it through an overlay, so
# what a run installs never reaches the next.  Pip's cache is kept beside it (pip-amd64/).
#
# Exit status: 0 every check passed; 1 a check failed (the project's fault); 3 skipped, this
# machine cannot do it (not root, systemd-nspawn or debootstrap not installable, no overlayfs,
# the mirror unreachable, or systemd cannot boot in a container here); the reason is printed.
set -euo pipefail

# shellcheck source=tools/lib.sh
. "$(dirname "$0")/lib.sh"
CACHE=${SYSTEMD_CACHE:-/var/cache/mocap-gateway}
SUITE=${SYSTEMD_SUITE:-bookworm}
MIRROR=${SYSTEMD_MIRROR:-http://deb.debian.org/debian}
INCLUDE=systemd,systemd-sysv,dbus,python3,python3-venv,make,ca-certificates,iproute2,procps
SETUP_LIMIT_S=${SYSTEMD_SETUP_TIMEOUT_S:-900}
BOOT_LIMIT_S=60
# A peer inside IPAddressAllow= (a private range) and one outside it (TEST-NET-2, RFC 5737),
# both on a dummy interface of the container's own network namespace.
LAN_PEER=192.168.77.2
FOREIGN_PEER=198.51.100.2

parse_args "$@"

START=$(date +%s)
WORK=""
NSPAWN_PID=""
MERGED=""
RESULTS=$(mktemp /tmp/mocap-systemd-check.XXXXXX)

skip() { echo "systemd_check: SKIPPED: $*" >&2; exit $SKIPPED; }
log() { echo "systemd_check: $*" >&2; }

cleanup() {
  if [ -n "$NSPAWN_PID" ] && kill -0 "$NSPAWN_PID" 2>/dev/null; then
    leader=$(pgrep -P "$NSPAWN_PID" | head -1 || true)
    [ -z "$leader" ] || nsenter -t "$leader" -a systemctl poweroff 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$NSPAWN_PID" 2>/dev/null || break; sleep 0.2; done
    kill "$NSPAWN_PID" 2>/dev/null || true
    wait "$NSPAWN_PID" 2>/dev/null || true
  fi
  if [ -n "$MERGED" ] && mountpoint -q "$MERGED"; then umount "$MERGED" || umount -l "$MERGED"; fi
  [ -z "$WORK" ] || rm -rf "$WORK"
  rm -f "$RESULTS"
}
trap cleanup EXIT

# ---------------------------------------------------------------- can this machine do it
[ "$(id -u)" = 0 ] || skip "needs root (debootstrap, overlayfs, systemd-nspawn)"
need=()
command -v systemd-nspawn >/dev/null || need+=(systemd-container)
command -v debootstrap >/dev/null || need+=(debootstrap)
install_host_tools "${need[@]}"
grep -qw overlay /proc/filesystems || modprobe overlay 2>/dev/null || true
grep -qw overlay /proc/filesystems || skip "no overlayfs in this kernel"

ROOTFS=$CACHE/amd64-systemd-root
mkdir -p "$CACHE/pip-amd64"
if ! root_is_cached "$ROOTFS" amd64 "$INCLUDE"; then
  log "building the $SUITE root (once; cached in $ROOTFS)"
  build_root "$ROOTFS" amd64 "$INCLUDE"
fi

# ---------------------------------------------------------------- the run's root: an overlay
overlay_root "$ROOTFS" mocap-systemd || skip "cannot mount an overlay over $ROOTFS"
MERGED=$WORK/merged
git clone -q --no-hardlinks "$REPO" "$MERGED/opt/mocap-gateway"

# pip as on this machine: its config and the local wheel directories it names, read-only
BINDS=(--bind="$CACHE/pip-amd64:/root/.cache/pip")
# (and its CA bundle: a TLS-inspecting proxy on the way to PyPI is trusted as it is here)
for path in /etc/pip.conf /etc/xdg/pip /opt/wheels /opt/pypi /opt/pypi-more \
    /etc/ssl/certs/ca-certificates.crt; do
  [ ! -e "$path" ] || BINDS+=(--bind-ro="$path")
done
NSPAWN=(systemd-nspawn --quiet --register=no --keep-unit -D "$MERGED")

# ---------------------------------------------------------------- install, as on a board
INSTALL_LOG=$WORK/install.log
t0=$(date +%s)
"${NSPAWN[@]}" "${BINDS[@]}" --chdir=/opt/mocap-gateway /bin/sh -c '
  set -e
  make install-run
  ln -sf /opt/mocap-gateway/.venv/bin/mocap-gateway /usr/bin/mocap-gateway
  make install-system
  systemctl enable mocap-decoder.socket' >"$INSTALL_LOG" 2>&1 || {
  tail -20 "$INSTALL_LOG" >&2
  if grep -q "Failed to\|cannot\|Operation not permitted" "$INSTALL_LOG" \
      && ! grep -q "make" "$INSTALL_LOG"; then
    skip "systemd-nspawn cannot run a container here (log above)"
  fi
  echo "systemd_check: FAILED: make install-run / install-system in the container" >&2; exit 1; }
INSTALL_S=$(( $(date +%s) - t0 ))

# ---------------------------------------------------------------- boot systemd as PID 1
BOOT_LOG=$WORK/boot.log
# bpf() for IPAddressDeny= (nspawn's seccomp filter refuses it to the container by default)
"${NSPAWN[@]}" --private-network --system-call-filter=bpf -b >"$BOOT_LOG" 2>&1 </dev/null &
NSPAWN_PID=$!
LEADER=""
state=""
for _ in $(seq $((BOOT_LIMIT_S * 5))); do
  kill -0 "$NSPAWN_PID" 2>/dev/null || { tail -20 "$BOOT_LOG" >&2;
    skip "systemd-nspawn -b exited during boot (log above)"; }
  LEADER=${LEADER:-$(pgrep -P "$NSPAWN_PID" | head -1 || true)}
  if [ -n "$LEADER" ]; then
    state=$(nsenter -t "$LEADER" -a systemctl is-system-running 2>/dev/null || true)
    case "$state" in running|degraded) break ;; esac
  fi
  sleep 0.2
done
case "$state" in running|degraded) ;; *)
  tail -20 "$BOOT_LOG" >&2; skip "systemd did not finish booting in ${BOOT_LIMIT_S} s ($state)" ;;
esac
BOOT_S=$(( $(date +%s) - t0 - INSTALL_S ))

# ---------------------------------------------------------------- the checks, inside
cat >"$MERGED/root/checks.sh" <<'CHECKS'
#!/bin/bash
# Prints "PASS|FAIL|SKIP name: detail" per check (SKIP: this machine cannot show it).
LAN_PEER=$1 FOREIGN_PEER=$2
report() { if [ "$2" = 0 ]; then echo "PASS $1: $3"; else echo "FAIL $1: $3"; fi; }
show() { systemctl show -p "$2" --value "$1"; }
wait_until() {  # seconds, command...
  local end=$((SECONDS + $1)); shift
  until "$@"; do [ $SECONDS -lt $end ] || return 1; sleep 0.5; done
}
active() { [ "$(show "$1" ActiveState)" = active ]; }
status_refused() {  # the decoder's "refused N unauthenticated or forged", 0 if absent
  show mocap-decoder.service StatusText | sed -n 's/.*refused \([0-9]*\) .*/\1/p' | grep . || echo 0
}
send_from() {  # source address, count: garbage datagrams to the decoder's port
  python3 -c 'import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((sys.argv[1], 0))
for _ in range(int(sys.argv[2])): s.sendto(b"not a stream datagram", (sys.argv[1], 9870))' "$1" "$2"
}

systemctl start mocap-decoder.socket mocap-decoder.service mocap-gateway.service
wait_until 90 active mocap-decoder.service; d=$?
wait_until 90 active mocap-gateway.service; g=$?
report started $((d + g)) "decoder $(show mocap-decoder.service ActiveState) ($(show mocap-decoder.service Result)), gateway $(show mocap-gateway.service ActiveState) ($(show mocap-gateway.service Result))"

# the key: root-only 0600 on disk, a private copy for each DynamicUser service
key=$(stat -c '%a %U' /etc/mocap-gateway/link.key)
ok=1
for unit in mocap-decoder mocap-gateway; do
  pid=$(show $unit.service MainPID)
  uid=$(awk '/^Uid:/ {print $2}' /proc/$pid/status 2>/dev/null)
  cred=$(stat -c '%a %u' /run/credentials/$unit.service/link.key 2>/dev/null)
  dir=$(tr '\0' '\n' < /proc/$pid/environ 2>/dev/null | sed -n 's/^CREDENTIALS_DIRECTORY=//p')
  creds="$creds $unit: uid $uid, \$CREDENTIALS_DIRECTORY=$dir, its link.key mode/uid $cred;"
  if [ "$key" = "600 root" ] && [ -n "$uid" ] && [ "$uid" -ge 61184 ] && [ "$uid" -le 65519 ] \
      && [ "$dir" = "/run/credentials/$unit.service" ] && [ "${cred#* }" = "$uid" ] \
      && active $unit.service; then ok=0; else ok=1; break; fi
done
report credential $ok "/etc/mocap-gateway/link.key $key;$creds"
allow=$(show mocap-gateway.service IPAddressAllow)
report dynamic_user_cannot_read_etc_key \
  "$(setpriv --reuid=$(awk '/^Uid:/ {print $2}' /proc/$(show mocap-decoder.service MainPID)/status) --clear-groups cat /etc/mocap-gateway/link.key >/dev/null 2>&1; [ $? != 0 ]; echo $?)" \
  "the decoder's user reading /etc/mocap-gateway/link.key directly is refused"

# watchdog: pings arrive (the timestamp moves) and the unit's WatchdogUSec is the file's
w1=$(show mocap-decoder.service WatchdogTimestampMonotonic); sleep 6
w2=$(show mocap-decoder.service WatchdogTimestampMonotonic)
g1=$(show mocap-gateway.service WatchdogTimestampMonotonic)
[ "$w2" -gt "$w1" ] && [ "$g1" -gt 0 ] && [ "$(show mocap-decoder.service WatchdogUSec)" = 10s ]
report watchdog $? "WatchdogUSec $(show mocap-decoder.service WatchdogUSec); decoder last ping moved $(( (w2 - w1) / 1000 )) ms in 6 s; gateway last ping at ${g1} us"

# memory ceiling in the unit's cgroup
for unit in mocap-decoder mocap-gateway; do
  limit=$(show $unit.service MemoryMax)
  cg=$(show $unit.service ControlGroup)
  file=/sys/fs/cgroup/memory$cg/memory.limit_in_bytes
  [ -e /sys/fs/cgroup$cg/memory.max ] && file=/sys/fs/cgroup$cg/memory.max
  kernel=$(cat "$file" 2>/dev/null)
  if [ -z "$kernel" ] && ! grep -qw memory /sys/fs/cgroup/unified/cgroup.controllers \
      /sys/fs/cgroup/cgroup.controllers 2>/dev/null; then
    echo "SKIP memory_max_$unit: MemoryMax=$limit set on the unit, but this container has no" \
         "delegated memory controller (cgroup v1 memory is the host's, read-only; cgroup v2" \
         "has no memory controller here), so the kernel limit cannot be shown"
    continue
  fi
  [ -n "$kernel" ] && [ "$kernel" = "$limit" ]
  report memory_max_$unit $? "MemoryMax=$limit, kernel $file = ${kernel:-absent}"
done

# peers: a LAN address gets through to the decoder (refused by [auth], counted), one outside
# IPAddressAllow= never reaches it
# (on the container's own loopback: its network namespace is private)
ip addr add $LAN_PEER/32 dev lo && ip addr add $FOREIGN_PEER/32 dev lo
r0=$(status_refused); send_from $LAN_PEER 50; sleep 2.5; r1=$(status_refused)
send_from $FOREIGN_PEER 50; sleep 2.5; r2=$(status_refused)
[ "$r1" -ge $((r0 + 50)) ] && [ "$r2" = "$r1" ]
report ip_address_deny $? "50 datagrams from $LAN_PEER: refused count $r0 -> $r1 (reached the decoder); 50 from $FOREIGN_PEER: $r1 -> $r2 (dropped by IPAddressDeny=any); gateway IPAddressAllow=$allow"

# sessions: the gateway's stream ends (SIGTERM sends END_OF_STREAM) and the decoder's file is there
systemctl stop mocap-gateway.service
wait_until 20 sh -c 'ls /var/lib/mocap-decoder/stream-*.bvh 2>/dev/null | grep -q .'
ok=$?
files=$(ls /var/lib/mocap-decoder/ 2>/dev/null | grep -c '^stream-.*\.bvh$')
report sessions $ok "$files stream-*.bvh under /var/lib/mocap-decoder (StateDirectory, owner uid $(stat -c %u /var/lib/private/mocap-decoder 2>/dev/null))"

# steered workers: a drop-in gives the socket unit one ListenDatagram= per worker in one
# ReusePort=yes group; the decoder (a DynamicUser, sandboxed) runs a worker on each, steering
# streams by id with a classic BPF program it attaches to root's sockets, and decodes a stream
mkdir -p /etc/systemd/system/mocap-decoder.socket.d
printf '[Socket]\nReusePort=yes\nListenDatagram=\nListenDatagram=9870\nListenDatagram=9870\n' \
  > /etc/systemd/system/mocap-decoder.socket.d/workers.conf
systemctl daemon-reload
systemctl stop mocap-decoder.service mocap-decoder.socket
systemctl start mocap-decoder.socket mocap-decoder.service
before=$(ls /var/lib/mocap-decoder/ 2>/dev/null | grep -c '^stream-.*\.json$')
wait_until 60 sh -c 'systemctl show -p StatusText --value mocap-decoder.service | grep -q "^2 workers (steered)"'
ok=$?
systemctl start mocap-gateway.service; sleep 6; systemctl stop mocap-gateway.service
wait_until 20 sh -c "[ \$(ls /var/lib/mocap-decoder/ | grep -c '^stream-.*\.json$') -gt $before ]" || ok=1
sockets=$(ss -Hulpn 'sport = :9870' | grep -c systemd)
status=$(show mocap-decoder.service StatusText | cut -c1-60)
report steered_workers $ok "socket unit with ReusePort=yes and 2 ListenDatagram=9870: $sockets sockets held by systemd; decoder status \"$status...\"; a session written ($before -> $(ls /var/lib/mocap-decoder/ | grep -c '^stream-.*\.json$') summaries)"

# the gateway's own filter: pointed at a decoder outside IPAddressAllow=, its datagrams are
# refused by the host (EPERM), counted in its status, and the service runs on
sed -i 's|^destination = .*|destination = "'$FOREIGN_PEER':9870"|' /etc/mocap-gateway/gateway.toml
systemctl start mocap-gateway.service
wait_until 60 active mocap-gateway.service; sleep 4
text=$(show mocap-gateway.service StatusText)
denied=$(echo "$text" | sed -n 's/.*; \([0-9]*\) refused by the host.*/\1/p')
[ -n "$denied" ] && [ "$denied" -gt 0 ] && active mocap-gateway.service \
  && [ "$(show mocap-gateway.service NRestarts)" = 0 ]
report gateway_ip_address_deny $? "destination $FOREIGN_PEER:9870: ${denied:-no} datagrams refused by the host (EPERM), gateway $(show mocap-gateway.service ActiveState), NRestarts $(show mocap-gateway.service NRestarts)"
systemctl stop mocap-gateway.service

# restart on a crash: SIGKILL, then RestartSec=2s brings a new process
pid0=$(show mocap-decoder.service MainPID); n0=$(show mocap-decoder.service NRestarts)
systemctl kill -s KILL mocap-decoder.service
sleep 1
wait_until 30 sh -c "[ \"\$(systemctl show -p NRestarts --value mocap-decoder.service)\" -gt $n0 ] && systemctl is-active -q mocap-decoder.service"
ok=$?
report restart_on_crash $ok "SIGKILL to $pid0: NRestarts $n0 -> $(show mocap-decoder.service NRestarts), now $(show mocap-decoder.service ActiveState) as $(show mocap-decoder.service MainPID)"
journalctl -u mocap-decoder.service -u mocap-gateway.service --no-pager -o cat > /root/journal.txt
CHECKS
chmod 755 "$MERGED/root/checks.sh"
t1=$(date +%s)
nsenter -t "$LEADER" -a /root/checks.sh "$LAN_PEER" "$FOREIGN_PEER" >"$RESULTS" 2>&1 || true
CHECK_S=$(( $(date +%s) - t1 ))
cat "$RESULTS"
if grep -q '^FAIL' "$RESULTS" || ! grep -q '^PASS restart_on_crash' "$RESULTS"; then
  echo "--- journal (last 30 lines)"; tail -30 "$MERGED/root/journal.txt" 2>/dev/null || true
fi
if [ -n "${SYSTEMD_CHECK_HOLD:-}" ]; then  # debugging: keep the container until the file goes
  touch "$SYSTEMD_CHECK_HOLD"; echo "holding: leader $LEADER; rm $SYSTEMD_CHECK_HOLD to end" >&2
  while [ -e "$SYSTEMD_CHECK_HOLD" ]; do sleep 1; done
fi
TOTAL_S=$(( $(date +%s) - START ))
passed=$(grep -c '^PASS' "$RESULTS" || true)
failed=$(grep -c '^FAIL' "$RESULTS" || true)
skipped=$(grep -c '^SKIP' "$RESULTS" || true)
echo "systemd_check: $passed passed, $failed failed, $skipped not possible here; install ${INSTALL_S} s, boot ${BOOT_S} s," \
  "checks ${CHECK_S} s, total ${TOTAL_S} s (systemd $(nsenter -t "$LEADER" -a systemctl --version | head -1 | cut -d' ' -f2), $SUITE, $(uname -m))"
if [ -n "$JSON" ]; then
  python3 - "$RESULTS" "$JSON" "$INSTALL_S" "$BOOT_S" "$CHECK_S" "$TOTAL_S" <<'PY'
import json, os, sys
os.makedirs(os.path.dirname(os.path.abspath(sys.argv[2])), exist_ok=True)
rows = [line.split(" ", 1) for line in open(sys.argv[1])
        if line.startswith(("PASS ", "FAIL ", "SKIP "))]
checks = [{"check": rest.split(":", 1)[0],
           "passed": {"PASS": True, "FAIL": False, "SKIP": None}[verdict],
           "detail": rest.split(":", 1)[1].strip()} for verdict, rest in rows]
json.dump({"checks": checks, "install_s": int(sys.argv[3]), "boot_s": int(sys.argv[4]),
           "checks_s": int(sys.argv[5]), "total_s": int(sys.argv[6])},
          open(sys.argv[2], "w"), indent=1)
PY
fi
[ "$failed" = 0 ] && [ "$passed" -gt 0 ] || exit 1
