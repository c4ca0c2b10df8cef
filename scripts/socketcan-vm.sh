#!/usr/bin/env bash
# Run COMMAND in this repository inside a Linux VM whose kernel has SocketCAN, with vcan0 up, and
# exit with COMMAND's exit code. For machines whose own kernel has no AF_CAN.
#
#   scripts/socketcan-vm.sh .venv/bin/python -m pytest -m socketcan
#   scripts/socketcan-vm.sh --check        # install what is missing and check; boot nothing
#
# The VM is QEMU running Debian's kernel (linux-image-amd64) on a read-only snapshot of this
# machine's filesystem (virtme-ng); the repository is shared read-write, so what COMMAND writes
# in it stays. The VM has no network device (QEMU -net none; the guest has lo and vcan0 only).
# Missing tools are installed: Debian's qemu-system-x86, linux-image-amd64, can-utils and
# busybox-static (apt-get, as root), and PyPI's virtme-ng in a venv of its own.
#
# Settings (environment):
#   SOCKETCAN_VM_TIMEOUT  s before the VM is killed (default 600); then the exit code is 124
#   SOCKETCAN_VM_CPUS     guest CPUs (default 1). Under TCG each takes a whole host core.
#   SOCKETCAN_VM_MEMORY   guest memory (default 4G)
#   SOCKETCAN_VM_KVM      1: let QEMU use /dev/kvm (default: TCG, which runs a stock kernel anywhere)
#   SOCKETCAN_VM_TOOLS    the virtme-ng venv (default ~/.cache/canarm-hil/virtme-ng)
# Exit codes: COMMAND's; 124 timed out; 125 the VM could not be set up or did not run COMMAND.
set -euo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
TIMEOUT=${SOCKETCAN_VM_TIMEOUT:-600}
CPUS=${SOCKETCAN_VM_CPUS:-1}
MEMORY=${SOCKETCAN_VM_MEMORY:-4G}
TOOLS=${SOCKETCAN_VM_TOOLS:-${HOME:-/root}/.cache/canarm-hil/virtme-ng}
VIRTME_NG=virtme-ng==1.42

say() { echo "socketcan-vm: $*" >&2; }
fail() { say "$*"; exit 125; }

check_only=0
if [ "${1:-}" = "--check" ]; then
  check_only=1
  shift
elif [ $# -eq 0 ]; then
  echo "usage: scripts/socketcan-vm.sh COMMAND [ARG...]   (or --check)" >&2
  exit 2
fi

[ "$(uname -s)" = Linux ] || fail "needs Linux (this is $(uname -s))"
[ "$(uname -m)" = x86_64 ] || fail "needs an x86_64 machine (this is $(uname -m))"

# -- tools ---------------------------------------------------------------------------------------
kernel_with_vcan() {  # the newest /boot/vmlinuz-VERSION whose modules include vcan
  local k v
  for k in $(ls -1v /boot/vmlinuz-* 2>/dev/null | tac); do
    v=${k#/boot/vmlinuz-}
    if ls /lib/modules/"$v"/kernel/drivers/net/can/vcan.ko* >/dev/null 2>&1; then
      echo "$k"
      return 0
    fi
  done
  return 1
}

missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
{ command -v candump >/dev/null && command -v cangen >/dev/null; } || missing+=(can-utils)
[ -x /bin/busybox ] || [ -x /usr/bin/busybox ] || missing+=(busybox-static)
kernel_with_vcan >/dev/null || missing+=(linux-image-amd64)
if [ ${#missing[@]} -gt 0 ]; then
  [ "$(id -u)" = 0 ] || fail "missing ${missing[*]}; install them (as root: apt-get install ${missing[*]}) or run this as root"
  command -v apt-get >/dev/null || fail "missing ${missing[*]} and no apt-get to install them"
  say "installing ${missing[*]} (apt-get update, then apt-get install --no-install-recommends)"
  apt-get update -qq >&2 || fail "apt-get update failed"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2 \
    || fail "apt-get install ${missing[*]} failed"
fi
KERNEL=$(kernel_with_vcan) || fail "no kernel in /boot with the vcan module"
if [ ! -x "$TOOLS/bin/vng" ]; then
  say "installing $VIRTME_NG into $TOOLS (a venv of its own)"
  python3 -m venv "$TOOLS" >&2 || fail "cannot make the venv $TOOLS"
  "$TOOLS/bin/python" -m pip install --quiet --disable-pip-version-check "$VIRTME_NG" >&2 \
    || fail "pip install $VIRTME_NG failed"
fi
if [ "$check_only" = 1 ]; then
  say "ready: kernel $KERNEL, QEMU $(qemu-system-x86_64 --version | head -1 | awk '{print $4}'), $("$TOOLS/bin/vng" --version 2>&1 | head -1)"
  exit 0
fi

# -- what the guest runs -------------------------------------------------------------------------
# The repository and the Python installation the venv uses are shared again with cache=loose (the
# guest caches their files and metadata): the project's import went from about a minute to seconds.
# The .pyc files are written here on the host, where it is quick; in the guest Python finds them.
PYTHON_HOME=""
if [ -x "$REPO/.venv/bin/python" ]; then
  PYTHON_HOME=$("$REPO/.venv/bin/python" -c 'import sys; print(sys.base_prefix)')
  case "$PYTHON_HOME" in /usr|/usr/local|"$REPO"*) PYTHON_HOME="" ;; esac
  "$REPO/.venv/bin/python" -m compileall -q -j 0 "$REPO/hil" "$REPO/master" "$REPO/firmware_emu" \
    "$REPO/dbc" "$REPO/tests" >/dev/null 2>&1 || true
fi
WORK=$(mktemp -d /tmp/socketcan-vm.XXXXXX)
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT
{
  echo 'set -u'
  echo 'remount() {  # the share at $1 again, with cache=loose'
  echo '  local tag; tag=$(awk -v m="$1" '"'"'$2 == m && $3 == "9p" {print $1}'"'"' /proc/mounts)'
  echo '  [ -n "$tag" ] || return 0'
  echo '  umount "$1" && mount -t 9p -o trans=virtio,version=9p2000.L,access=any,msize=512000,cache=loose "$tag" "$1"'
  echo '}'
  printf 'remount %q\n' "$REPO"
  [ -n "$PYTHON_HOME" ] && printf 'remount %q\n' "$PYTHON_HOME"
  echo 'modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 up || { echo "socketcan-vm: cannot bring up vcan0" >&2; exit 125; }'
  echo 'links=$(ls /sys/class/net | sort | tr "\n" " ")'
  echo '[ "$links" = "lo vcan0 " ] || { echo "socketcan-vm: the guest has network devices besides lo and vcan0: $links" >&2; exit 125; }'
  echo 'echo "socketcan-vm: $(uname -r), $(nproc) CPU(s), network devices: $links(booted in $(cut -d" " -f1 /proc/uptime) s)" >&2'
  printf 'export HOME=%q PATH=%q CI=%q PYTEST_ADDOPTS=%q SOCKETCAN_VM=1\n' "${HOME:-/root}" "$PATH" "${CI:-}" "${PYTEST_ADDOPTS:-}"
  printf 'cd %q || exit 125\n' "$REPO"
  echo 'SECONDS=0'
  printf '%q ' "$@"
  echo '</dev/null'
  echo 'rc=$?'
  echo 'echo "socketcan-vm: the command took $(( ${SECONDS} )) s in the guest" >&2'
  printf 'echo $rc > %q\n' "$WORK/rc"
} > "$WORK/guest.sh"

VNG_ARGS=(--run "$KERNEL" --cpus "$CPUS" --memory "$MEMORY" --cwd / --rwdir="$REPO" --rwdir="$WORK")
[ -n "$PYTHON_HOME" ] && VNG_ARGS+=(--rodir="$PYTHON_HOME")
[ "${SOCKETCAN_VM_KVM:-0}" = 1 ] || VNG_ARGS+=(--disable-kvm)
say "booting $KERNEL in QEMU ($CPUS CPU(s), $MEMORY$( [ "${SOCKETCAN_VM_KVM:-0}" = 1 ] || echo ', TCG: no KVM'), no network device; at most $TIMEOUT s) to run: $*"
start=$(date +%s)
set +e
# (through a pipe: QEMU reopens its stdout, which would truncate a file it is redirected to)
PATH="$TOOLS/bin:$PATH" timeout --kill-after=15 "$TIMEOUT" vng "${VNG_ARGS[@]}" --exec "bash $WORK/guest.sh" \
  </dev/null 2>&1 | cat
vm=${PIPESTATUS[0]}
set -e
took=$(( $(date +%s) - start ))
if [ -s "$WORK/rc" ]; then
  rc=$(cat "$WORK/rc")
  say "the VM ran the command in $took s: exit code $rc"
  exit "$rc"
fi
if [ "$vm" = 124 ] || [ "$vm" = 137 ]; then
  say "timed out after $TIMEOUT s (SOCKETCAN_VM_TIMEOUT)"
  exit 124
fi
say "the VM did not run the command (vng exit code $vm, after $took s)"
exit 125
