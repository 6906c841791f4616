#!/usr/bin/env bash
# Stop the single-node Slurm that scripts/slurm/start.sh started: slurmd, slurmctld, and munged
# if start.sh was the one that started it. Idempotent. `--clean` also deletes the state folder
# (queued jobs, logs). Environment: CAPCLI_SLURM_DIR (default /tmp/capcli-slurm).
set -uo pipefail

STATE=${CAPCLI_SLURM_DIR:-/tmp/capcli-slurm}
export SLURM_CONF=$STATE/slurm.conf
PATH=$PATH:/usr/sbin
say() { echo "slurm: $*" >&2; }

stop_pid() {  # stop_pid NAME PIDFILE: TERM, wait up to 15 s, then KILL
    local name=$1 file=$2 pid
    [ -f "$file" ] || { say "$name not running"; return 0; }
    pid=$(cat "$file")
    if ! kill -0 "$pid" 2>/dev/null; then say "$name not running"; rm -f "$file"; return 0; fi
    kill -TERM "$pid" 2>/dev/null
    for _ in $(seq 75); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
    if kill -0 "$pid" 2>/dev/null; then kill -KILL "$pid" 2>/dev/null; say "$name killed"; else say "$name stopped"; fi
    rm -f "$file"
}

if [ -f "$STATE/slurmctld.pid" ] && command -v scancel >/dev/null 2>&1; then
    scancel --full --quiet --user="$(id -un)" 2>/dev/null || true  # no job outlives its cluster
fi
stop_pid slurmd "$STATE/slurmd.pid"
stop_pid slurmctld "$STATE/slurmctld.pid"
if [ -f "$STATE/munge.started" ]; then
    stop_pid munged /run/munge/munged.pid
    rm -f "$STATE/munge.started"
else
    say "munged left alone (start.sh did not start it)"
fi
if [ "${1:-}" = "--clean" ]; then
    if [ -f /etc/slurm/slurm.conf ] && head -1 /etc/slurm/slurm.conf | grep -q "^# capcli single-node Slurm"; then
        rm -f /etc/slurm/slurm.conf
    fi
    rm -rf "$STATE"
    say "removed $STATE"
fi
echo stopped
