# shellcheck shell=bash
# What the two root-run tools share (tools/board_emulated.sh, tools/systemd_check.sh): their
# command line, the host tools from apt-get, the pristine Debian root built once and cached, and
# the overlay on it that one run works in.  Sourced, not run; the sourcing script defines
# skip (print why, exit $SKIPPED) and log before calling these, and its trap removes $WORK.

# (SKIPPED, REPO and JSON are set here for the sourcing script.)
# shellcheck disable=SC2034
# Exit status of a run this machine cannot do (`.ci/run` prints why and goes on).
SKIPPED=3
REPO=$(cd "$(dirname "$0")/.." && pwd)

# parse_args "$@": `--json PATH` into $JSON; -h prints the calling script's header comment.
parse_args() {
  JSON=""
  while [ $# -gt 0 ]; do
    case "$1" in
      --json)
        [ $# -ge 2 ] || { echo "$(basename "$0"): --json needs a path" >&2; exit 2; }
        JSON=$2; shift 2 ;;
      -h|--help) awk 'NR > 1 && !/^#/ { exit } NR > 1 { sub(/^# ?/, ""); print }' "$0"; exit 0 ;;
      *) echo "$(basename "$0"): unknown argument: $1" >&2; exit 2 ;;
    esac
  done
}

# install_host_tools PACKAGE...: Debian packages this host lacks, from apt-get (the index
# updated only when an install from the present one fails); skipped when they cannot be had.
install_host_tools() {
  [ $# -gt 0 ] || return 0
  command -v apt-get >/dev/null || skip "no apt-get to install $*"
  log "installing $* (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  timeout 300 apt-get install -y -q --no-install-recommends "$@" </dev/null >/dev/null ||
    { timeout 300 apt-get update -q </dev/null >/dev/null &&
      timeout 300 apt-get install -y -q --no-install-recommends "$@" </dev/null >/dev/null; } ||
    skip "apt-get could not install $*"
}

# The stamp a pristine root holds: what built it, so that another suite or package set (or an
# interrupted build, which leaves none) builds it anew.
ROOT_STAMP=.mocap-gateway-root
root_stamp() {  # ARCH INCLUDE
  echo "debootstrap --arch=$1 --variant=minbase --include=$2 $SUITE"
}

# root_is_cached ROOTFS ARCH INCLUDE: whether ROOTFS was built by exactly this debootstrap.
root_is_cached() {
  [ "$(cat "$1/$ROOT_STAMP" 2>/dev/null)" = "$(root_stamp "$2" "$3")" ]
}

# build_root ROOTFS ARCH INCLUDE: debootstrap --variant=minbase of $SUITE from $MIRROR into
# ROOTFS (bounded by $SETUP_LIMIT_S; its .debs under $CACHE/debs-ARCH, its log beside ROOTFS);
# built aside and moved into place once whole.  Skipped when debootstrap fails.
build_root() {
  local rootfs=$1 arch=$2 include=$3 build_log=$1.debootstrap.log
  rm -rf "$rootfs" "$rootfs.new"
  mkdir -p "$CACHE/debs-$arch"
  timeout "$SETUP_LIMIT_S" debootstrap --arch="$arch" --variant=minbase --include="$include" \
    --cache-dir="$CACHE/debs-$arch" "$SUITE" "$rootfs.new" "$MIRROR" >"$build_log" 2>&1 ||
    { tail -5 "$build_log" >&2; rm -rf "$rootfs.new";
      skip "debootstrap of the $SUITE $arch root failed (log: $build_log)"; }
  root_stamp "$arch" "$include" > "$rootfs.new/$ROOT_STAMP"
  mv "$rootfs.new" "$rootfs"
}

# overlay_root ROOTFS PREFIX: a fresh $WORK (/var/tmp/PREFIX.XXXXXX) holding upper/, work/ and
# merged/, and ROOTFS mounted read-only under an overlay on $WORK/merged, so that what a run
# writes never reaches the next.  Returns non-zero when the overlay cannot be mounted.
overlay_root() {
  WORK=$(mktemp -d "/var/tmp/$2.XXXXXX")
  mkdir -p "$WORK/upper" "$WORK/work" "$WORK/merged"
  mount -t overlay overlay -o "lowerdir=$1,upperdir=$WORK/upper,workdir=$WORK/work" \
    "$WORK/merged" 2>/dev/null
}
