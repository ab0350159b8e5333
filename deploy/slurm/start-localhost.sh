#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for the cluster bake's tests and for trying
# `make nightly`: Debian's munge + slurmctld + slurmd, started by hand (no systemd needed),
# listening on loopback addresses, everything they write under $SLURM_LOCAL_DIR.
#
#   deploy/slurm/start-localhost.sh     # installs the packages where missing (root), starts them
#   export SLURM_CONF=$SLURM_LOCAL_DIR/slurm.conf
#   deploy/slurm/stop-localhost.sh
#
# Facts this relies on (checked on Debian 12, Slurm 22.05, MUNGE 0.5.15; ../shared/cluster):
# the controller's name must be `hostname -s`; the node's hardware must be what `slurmd -C`
# detects (a larger RealMemory drains the node); no cgroups here, so linuxproc tracking and no
# task plugin; munged runs as `munge` with /run/munge owned by it; every client command needs
# SLURM_CONF (no /etc/slurm); `slurmctld -c` forgets an earlier run's jobs.
set -euo pipefail
DIR=${SLURM_LOCAL_DIR:-/tmp/mesh2nerf-slurm}
CTLD_PORT=${SLURM_CTLD_PORT:-6817}
SLURMD_PORT=${SLURM_SLURMD_PORT:-6818}
TIMEOUT=${SLURM_START_TIMEOUT:-60}

[ "$(id -u)" -eq 0 ] || { echo "start-localhost.sh: needs root (slurmd runs as root)" >&2; exit 2; }

missing=0
for f in /usr/sbin/munged /usr/sbin/slurmctld /usr/sbin/slurmd /usr/bin/sbatch; do
    [ -x "$f" ] || missing=1
done
if [ "$missing" = 1 ]; then
    echo "installing munge and slurm (Debian packages)"
    # The postinst scripts try to start services and cannot here: harmless.
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        munge slurmctld slurmd slurm-client >/dev/null
fi

# MUNGE: a key, its runtime folders owned by munge, the daemon as munge (setpriv execs, so $!
# is munged itself; --force gets past a stale socket of a killed run).
if [ ! -s /etc/munge/munge.key ]; then
    mungekey --create --keyfile=/etc/munge/munge.key
    chown munge:munge /etc/munge/munge.key && chmod 0600 /etc/munge/munge.key
fi
install -d -o munge -g munge -m 0755 /run/munge
install -d -o munge -g munge -m 0700 /var/log/munge
install -d -o munge -g munge -m 0711 /var/lib/munge
mkdir -p "$DIR"/{state,spool,log,run}
alive() { [ -s "$DIR/run/$1.pid" ] && kill -0 "$(cat "$DIR/run/$1.pid")" 2>/dev/null; }
# A munged that answers already (this machine's own, on a real cluster node) is used as it is:
# never started over with --force, and never stopped by stop-localhost.sh.
if ! alive munged && munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    echo "using the munged already running on this machine"
elif ! alive munged; then
    setpriv --reuid=munge --regid=munge --init-groups /usr/sbin/munged -F --force \
        >"$DIR/log/munged.out" 2>&1 &
    echo $! >"$DIR/run/munged.pid"
    for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
    munge -n | unmunge >/dev/null || { echo "munged did not start: $DIR/log/munged.out" >&2; exit 1; }
fi

HOST=$(hostname -s)
HW=$(/usr/sbin/slurmd -C | head -n1 | sed -e 's/^NodeName=[^ ]* //')
# (No command substitutions or backticks below: the heredoc expands them.)
cat >"$DIR/slurm.conf" <<CONF
ClusterName=mesh2nerf-local
SlurmctldHost=${HOST}(127.0.0.1)
SlurmctldPort=${CTLD_PORT}
SlurmdPort=${SLURMD_PORT}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=${DIR}/state
SlurmdSpoolDir=${DIR}/spool
SlurmctldPidFile=${DIR}/run/slurmctld.daemon.pid
SlurmdPidFile=${DIR}/run/slurmd.daemon.pid
SlurmctldLogFile=${DIR}/log/slurmctld.log
SlurmdLogFile=${DIR}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
MailProg=/bin/true
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
# A job whose dependency can never be met is cancelled, not left pending (22.05: this is a
# DependencyParameters option; under SchedulerParameters it is silently ignored).
DependencyParameters=kill_invalid_depend
MessageTimeout=10
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=600
KillWait=5
Waittime=0
NodeName=${HOST} NodeAddr=127.0.0.1 ${HW} State=UNKNOWN
PartitionName=local Nodes=${HOST} Default=YES MaxTime=INFINITE State=UP
CONF
rm -f "$DIR/cgroup.conf"
export SLURM_CONF="$DIR/slurm.conf"
if ! alive slurmctld; then
    /usr/sbin/slurmctld -D -c -f "$SLURM_CONF" >"$DIR/log/slurmctld.out" 2>&1 &
    echo $! >"$DIR/run/slurmctld.pid"
fi
if ! alive slurmd; then
    /usr/sbin/slurmd -D -f "$SLURM_CONF" >"$DIR/log/slurmd.out" 2>&1 &
    echo $! >"$DIR/run/slurmd.pid"
fi
t0=$(date +%s)
while :; do
    state=$(sinfo -h -N -n "$HOST" -o '%t' 2>/dev/null || true)
    case "$state" in idle|mix|alloc) break ;; esac
    for d in slurmctld slurmd; do
        alive "$d" || { echo "$d exited:" >&2; tail -n 20 "$DIR/log/$d.out" "$DIR/log/$d.log" >&2 2>/dev/null; exit 1; }
    done
    if [ $(( $(date +%s) - t0 )) -ge "$TIMEOUT" ]; then
        echo "node $HOST not idle after ${TIMEOUT}s (state '$state'); logs in $DIR/log" >&2
        exit 1
    fi
    sleep 0.5
done
echo "slurm up in $(( $(date +%s) - t0 )) s: node $HOST $state; export SLURM_CONF=$SLURM_CONF"
