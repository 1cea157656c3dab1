#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, for the sweep tests: Debian's slurm-wlm and munge, every daemon
# as root, state and logs under $FBM_SLURM_DIR (default /tmp/fbm-slurm). `start` installs the packages when
# missing (apt), writes slurm.conf, starts munged, slurmctld and slurmd, and waits until the node is idle;
# `stop` stops them. Source it or run `scripts/slurm_cluster.sh start|stop|env`; jobs need SLURM_CONF, which
# `env` prints.
set -euo pipefail
dir="${FBM_SLURM_DIR:-/tmp/fbm-slurm}"
conf="$dir/slurm.conf"

install() {
  if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
    [ "$(id -u)" = 0 ] || { echo "slurm_cluster.sh: slurm-wlm and munge are missing and this is not root: apt-get install slurm-wlm munge" >&2; exit 1; }
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge > /dev/null
  fi
}

start() {
  install
  [ "$(id -u)" = 0 ] || { echo "slurm_cluster.sh: the test cluster runs its daemons as root" >&2; exit 1; }
  stop 2> /dev/null || true
  # a fresh cluster every time: no jobs recovered from an earlier run's state
  rm -rf "$dir/state" "$dir/spool"
  mkdir -p "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
  local host cpus mem
  host="$(hostname -s)"
  cpus="$(nproc)"
  mem="$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)"
  cat > "$conf" <<CONF
ClusterName=fbmtest
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
KillWait=5
MinJobAge=600
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=fbm Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
  # munge: its key from the package (or a fresh one), the daemon as root with its socket in our folder
  [ -f /etc/munge/munge.key ] || { mkdir -p /etc/munge; dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 2> /dev/null; chmod 400 /etc/munge/munge.key; }
  mkdir -p /run/munge /var/lib/munge /var/log/munge
  munged --force --socket=/run/munge/munge.socket.2 --pid-file="$dir/munge/munged.pid" \
    --log-file="$dir/log/munged.log" --seed-file="$dir/munge/munged.seed" --key-file=/etc/munge/munge.key
  export SLURM_CONF="$conf"
  slurmctld -c -f "$conf"
  slurmd -f "$conf"
  for _ in $(seq 1 60); do
    if sinfo -h -o '%T' 2> /dev/null | grep -qE '^(idle|mixed)'; then
      echo "slurm_cluster.sh: node $host up ($cpus CPUs), SLURM_CONF=$conf" >&2
      return 0
    fi
    sleep 1
  done
  echo "slurm_cluster.sh: the node did not come up; logs in $dir/log" >&2
  sinfo >&2 || true
  tail -20 "$dir/log/slurmctld.log" "$dir/log/slurmd.log" >&2 || true
  exit 1
}

stop() {
  for p in "$dir/slurmd.pid" "$dir/slurmctld.pid" "$dir/munge/munged.pid"; do
    if [ -f "$p" ]; then kill "$(cat "$p")" 2> /dev/null || true; rm -f "$p"; fi
  done
  sleep 1
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  env) echo "export SLURM_CONF=$conf" ;;
  *) echo "usage: scripts/slurm_cluster.sh start|stop|env" >&2; exit 2 ;;
esac
