#!/usr/bin/env bash
# Install and start a single-node Slurm cluster on this machine (controller and
# compute node on localhost), for testing workflow/profiles/slurm.
#
#   sudo .ci/slurm-setup.sh          # idempotent: a second run only checks
#
# Debian/Ubuntu only (apt-get), as root. What it does:
#   1. apt-get install slurm-wlm munge           (skipped when already installed)
#   2. a munge key, if missing; munged started as user munge
#   3. /etc/slurm/slurm.conf for this host: select/cons_tres, proctrack/linuxproc,
#      task/none, no accounting, SlurmUser=root, CPUs/RealMemory from `slurmd -C`,
#      one default partition whose cores two jobs may share (OverSubscribe=FORCE:2).
#      It must be /etc/slurm/slurm.conf: the executor plugin's job steps drop
#      SLURM_* variables, so SLURM_CONF alone does not reach srun inside a job.
#   4. slurmctld and slurmd started (restarted when the config changed)
#   5. waits until `sinfo` reports the node idle; exits non-zero, saying why, if not.
#
# Environment: TRANSDYN_SLURM_TEST_PARTITION (partition name, default debug),
# TRANSDYN_SLURM_WAIT_S (seconds to wait for the node, default 60).
# No GPU is configured (GresTypes unset): the profile requests GPUs only when
# TRANSDYN_SLURM_GPUS is set (see workflow/profiles/slurm/config.yaml).
set -euo pipefail

CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
LOG_DIR=/var/log/slurm
PARTITION=${TRANSDYN_SLURM_TEST_PARTITION:-debug}
WAIT_S=${TRANSDYN_SLURM_WAIT_S:-60}

die() { echo "slurm-setup: ERROR: $*" >&2; exit 1; }
say() { echo "slurm-setup: $*"; }

[ "$(id -u)" -eq 0 ] || die "must run as root (installs packages, writes /etc/slurm, starts daemons)"

# ------------------------------------------------------------------ 1. packages
missing=()
for cmd in slurmctld slurmd sbatch squeue sinfo scontrol munged munge; do
    command -v "$cmd" >/dev/null 2>&1 || missing+=("$cmd")
done
if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null 2>&1 || die "missing ${missing[*]} and no apt-get to install slurm-wlm munge"
    say "installing slurm-wlm munge (missing: ${missing[*]})"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq || die "apt-get update failed"
    apt-get install -y -qq slurm-wlm munge >/dev/null || die "apt-get install slurm-wlm munge failed"
else
    say "slurm-wlm and munge already installed"
fi
id munge >/dev/null 2>&1 || die "user munge does not exist (the munge package creates it)"

# ------------------------------------------------------------------ 2. munge
install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
    say "creating /etc/munge/munge.key"
    if command -v mungekey >/dev/null 2>&1; then
        mungekey --create --keyfile=/etc/munge/munge.key --force
    else
        dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
    fi
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key

munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }
if munge_ok; then
    say "munged already running"
else
    say "starting munged"
    runuser -u munge -- /usr/sbin/munged || die "munged failed to start (see /var/log/munge/munged.log)"
    for _ in $(seq 20); do munge_ok && break; sleep 0.5; done
    munge_ok || die "munged started but munge -n | unmunge fails (see /var/log/munge/munged.log)"
fi

# ------------------------------------------------------------------ 3. slurm.conf
HOST=$(hostname -s)
# "NodeName=vm CPUs=2 Boards=1 SocketsPerBoard=1 CoresPerSocket=2 ThreadsPerCore=1 RealMemory=24151"
NODE_LINE=$(slurmd -C | head -1)
CPUS=$(sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' <<<"$NODE_LINE")
MEM=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$NODE_LINE")
TOPOLOGY=$(grep -o 'Boards=[0-9]* SocketsPerBoard=[0-9]* CoresPerSocket=[0-9]* ThreadsPerCore=[0-9]*' <<<"$NODE_LINE" || true)
[ -n "$CPUS" ] && [ -n "$MEM" ] || die "could not read CPUs/RealMemory from 'slurmd -C': $NODE_LINE"

install -d -m 0755 "$CONF_DIR" "$LOG_DIR" /var/spool/slurmctld /var/spool/slurmd

NEW_CONF=$(mktemp)
trap 'rm -f "$NEW_CONF"' EXIT
cat >"$NEW_CONF" <<EOF
# Written by transdyn's .ci/slurm-setup.sh: a single-node test cluster on $HOST.
ClusterName=transdyn-test
SlurmctldHost=$HOST(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CryptoType=crypto/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
# No slurmdbd: sacct has nothing to ask, so the profile polls with squeue.
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
# squeue shows finished jobs for MinJobAge seconds; the plugin needs >= 3x its
# first status-check interval to trust squeue.
MinJobAge=600
ReturnToService=2
InactiveLimit=0
KillWait=10
SlurmctldTimeout=60
SlurmdTimeout=120
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$CPUS $TOPOLOGY RealMemory=$MEM State=UNKNOWN
# OverSubscribe=FORCE:2 lets two jobs share a core (like snakemake -j4 on 2
# cores): most of a smoke job is Snakemake starting up, and without it one
# 2-CPU job (train_nn, train_eql, train_svgp) holds the whole 2-core node.
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:2
EOF

changed=0
if ! cmp -s "$NEW_CONF" "$CONF"; then
    say "writing $CONF ($HOST: $CPUS CPUs, $MEM MB)"
    install -m 0644 "$NEW_CONF" "$CONF"
    changed=1
else
    say "$CONF up to date"
fi

# ------------------------------------------------------------------ 4. daemons
# The pid of a running daemon: from its pid file, else by its exact process name
# (one started some other way, e.g. by the package's systemd unit).
daemon_pid() {  # name pidfile
    if [ -s "$2" ] && kill -0 "$(cat "$2")" 2>/dev/null; then cat "$2"; else pgrep -x "$1" | head -1 || true; fi
}

stop_daemon() {  # name pidfile
    local pid
    pid=$(daemon_pid "$1" "$2")
    if [ -n "$pid" ]; then
        say "stopping $1 (pid $pid; config changed)"
        kill "$pid"
        for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
        kill -0 "$pid" 2>/dev/null && die "$1 (pid $pid) did not stop"
    fi
    rm -f "$2"
}

if [ "$changed" -eq 1 ]; then
    stop_daemon slurmd /run/slurmd.pid
    stop_daemon slurmctld /run/slurmctld.pid
fi

pid=$(daemon_pid slurmctld /run/slurmctld.pid)
if [ -n "$pid" ]; then
    say "slurmctld already running (pid $pid)"
else
    say "starting slurmctld"
    /usr/sbin/slurmctld || die "slurmctld failed to start (see $LOG_DIR/slurmctld.log)"
fi
for _ in $(seq 40); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.5; done
scontrol ping 2>/dev/null | grep -q UP || die "slurmctld does not answer 'scontrol ping' (see $LOG_DIR/slurmctld.log)"

pid=$(daemon_pid slurmd /run/slurmd.pid)
if [ -n "$pid" ]; then
    say "slurmd already running (pid $pid)"
else
    say "starting slurmd"
    /usr/sbin/slurmd || die "slurmd failed to start (see $LOG_DIR/slurmd.log)"
fi

# ------------------------------------------------------------------ 5. node idle
state=""
for i in $(seq "$WAIT_S"); do
    state=$(sinfo -h -n "$HOST" -o %T 2>/dev/null | head -1 || true)
    case "$state" in
        idle|mixed|allocated|completing) break ;;
        down*|drain*|drained*|fail*)
            # A node left DOWN by an earlier run (e.g. a restart) is put back.
            scontrol update NodeName="$HOST" State=RESUME >/dev/null 2>&1 || true ;;
    esac
    sleep 1
done
case "$state" in
    idle|mixed|allocated|completing)
        say "ready: partition $PARTITION, node $HOST $state ($CPUS CPUs, $MEM MB)" ;;
    *)
        reason=$(sinfo -h -R -n "$HOST" 2>/dev/null || true)
        die "node $HOST is '${state:-unknown}' after ${WAIT_S}s, not idle${reason:+ (reason: $reason)}; see $LOG_DIR/slurmctld.log and $LOG_DIR/slurmd.log" ;;
esac
