#!/usr/bin/env bash
# Start a single-node Slurm on this machine: munged, slurmctld and slurmd (Debian's slurm-wlm).
# Idempotent: what already runs is left alone. Needs root (the daemons run as root, munged as munge).
#
#   sudo apt-get install -y slurm-wlm munge      # once
#   scripts/slurm/start.sh                       # start (or check) the cluster
#   export SLURM_CONF=/tmp/capcli-slurm/slurm.conf   # printed at the end; needed only when
#                                                # /etc/slurm/slurm.conf belongs to another cluster
#   scripts/slurm/stop.sh                        # stop what start.sh started
#
# Environment: CAPCLI_SLURM_DIR (state folder, default /tmp/capcli-slurm), CAPCLI_SLURM_WAIT
# (seconds to wait for the node, default 60), SLURMCTLD_PORT / SLURMD_PORT (6817 / 6818).
# Exit codes: 0 running (last line "started" or "already running"), 1 failed, 3 not installed.
set -euo pipefail

STATE=${CAPCLI_SLURM_DIR:-/tmp/capcli-slurm}
WAIT=${CAPCLI_SLURM_WAIT:-60}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CONF=$STATE/slurm.conf
ETC_CONF=/etc/slurm/slurm.conf
MARK="# capcli single-node Slurm"
export SLURM_CONF=$CONF

say() { echo "slurm: $*" >&2; }
die() { say "$*"; exit 1; }

for bin in munged munge slurmctld slurmd scontrol sinfo sbatch; do
    if ! command -v "$bin" >/dev/null 2>&1 && [ ! -x "/usr/sbin/$bin" ]; then
        say "$bin is not installed: apt-get install -y slurm-wlm munge"
        exit 3
    fi
done
[ "$(id -u)" = 0 ] || die "run as root (the daemons of this single-node cluster run as root)"
PATH=$PATH:/usr/sbin

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

# --- munge --------------------------------------------------------------------------------
munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }
if munge_ok; then
    say "munged already running"
else
    if [ ! -s /etc/munge/munge.key ]; then
        say "creating /etc/munge/munge.key"
        install -d -o munge -g munge -m 0700 /etc/munge
        runuser -u munge -- mungekey --create --keyfile=/etc/munge/munge.key
    fi
    install -d -o munge -g munge -m 0755 /run/munge
    install -d -o munge -g munge -m 0700 /var/lib/munge /var/log/munge
    runuser -u munge -- munged
    mkdir -p "$STATE"
    touch "$STATE/munge.started"  # stop.sh stops munged only if this script started it
    for _ in $(seq 50); do munge_ok && break; sleep 0.1; done
    munge_ok || die "munged did not start (see /var/log/munge/munged.log)"
    say "munged started"
fi

# --- configuration ------------------------------------------------------------------------
mkdir -p "$STATE/ctld" "$STATE/spool" "$STATE/log"
HOST=$(hostname -s)
# "NodeName=vm CPUs=2 Boards=1 SocketsPerBoard=1 CoresPerSocket=2 ThreadsPerCore=1 RealMemory=24105"
NODE=$(slurmd -C | head -1)
field() { sed -n "s/.*\b$1=\([0-9]*\).*/\1/p" <<<"$NODE"; }
MEMORY=$(( $(field RealMemory) > 2048 ? $(field RealMemory) - 1024 : $(field RealMemory) ))
sed -e "s|@STATE@|$STATE|g" -e "s|@HOST@|$HOST|g" -e "s|@CPUS@|$(field CPUs)|g" \
    -e "s|@BOARDS@|$(field Boards)|g" -e "s|@SOCKETS@|$(field SocketsPerBoard)|g" \
    -e "s|@CORES@|$(field CoresPerSocket)|g" -e "s|@THREADS@|$(field ThreadsPerCore)|g" \
    -e "s|@MEMORY@|$MEMORY|g" -e "s|@CTLD_PORT@|${SLURMCTLD_PORT:-6817}|g" \
    -e "s|@SLURMD_PORT@|${SLURMD_PORT:-6818}|g" "$HERE/slurm.conf.in" >"$CONF.new"
if ! cmp -s "$CONF.new" "$CONF" 2>/dev/null; then
    mv "$CONF.new" "$CONF"
    CHANGED=1
else
    rm -f "$CONF.new"
    CHANGED=0
fi
# Let sbatch/squeue find it without SLURM_CONF, unless another cluster's config is there.
if [ ! -e "$ETC_CONF" ] || head -1 "$ETC_CONF" | grep -q "^$MARK"; then
    mkdir -p /etc/slurm
    cp "$CONF" "$ETC_CONF"
fi

# --- daemons --------------------------------------------------------------------------------
STARTED=0
if alive "$STATE/slurmctld.pid"; then
    if [ "$CHANGED" = 1 ]; then scontrol reconfigure >/dev/null 2>&1 || true; fi
    say "slurmctld already running"
else
    slurmctld -f "$CONF" || die "slurmctld did not start (see $STATE/log/slurmctld.log)"
    STARTED=1
    say "slurmctld started"
fi
for _ in $(seq $((WAIT * 5))); do scontrol ping 2>/dev/null | grep -q "is UP" && break; sleep 0.2; done
scontrol ping 2>/dev/null | grep -q "is UP" || die "slurmctld is not answering (see $STATE/log/slurmctld.log)"
if alive "$STATE/slurmd.pid"; then
    say "slurmd already running"
else
    slurmd -f "$CONF" -N "$HOST" || die "slurmd did not start (see $STATE/log/slurmd.log)"
    STARTED=1
    say "slurmd started"
fi

# --- the node -----------------------------------------------------------------------------
state() { sinfo -h -n "$HOST" -o %T 2>/dev/null | head -1; }
for _ in $(seq $((WAIT * 2))); do
    case "$(state)" in
        idle*|mixed*|allocated*|completing*) break ;;
        down*|drain*|drained*|fail*) scontrol update nodename="$HOST" state=resume >/dev/null 2>&1 || true ;;
    esac
    sleep 0.5
done
case "$(state)" in
    idle*|mixed*|allocated*|completing*) ;;
    *) die "node $HOST is '$(state)', not idle (see $STATE/log/slurmd.log and 'scontrol show node $HOST')" ;;
esac
sinfo >&2
echo "export SLURM_CONF=$CONF"
if [ "$STARTED" = 1 ]; then echo started; else echo "already running"; fi
