#!/usr/bin/env bash
# A two-node Slurm cluster on this one machine, for testing the sbatch template:
#   ops/slurm/local-cluster.sh start   # installs Debian's slurm 22.05 + munge if missing, starts
#                                      # munged, slurmctld and two slurmd (n1, n2) on 127.0.0.1
#   ops/slurm/local-cluster.sh stop
# Needs root (apt-get, daemons). Each node claims CPUS cores whatever the machine has
# (SlurmdParameters=config_overrides), so 2 nodes × 2 tasks fit on a 2-core box.
set -euo pipefail
CPUS=${CPUS:-8}
STATE=/var/tmp/hyworld-slurm

stop() {
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
}

start() {
  if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    echo "local-cluster: installing slurm and munge" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      slurmctld slurmd slurm-client munge >/dev/null
  fi
  stop
  mkdir -p "$STATE"/{spool,ctld} /run/munge /run/slurm /var/log/slurm
  chown munge:munge /run/munge
  if ! pgrep -x munged >/dev/null; then
    runuser -u munge -- /usr/sbin/munged
  fi
  cat > /etc/slurm/slurm.conf <<CONF
ClusterName=hyworld-local
SlurmctldHost=localhost(127.0.0.1)
SlurmUser=root
SlurmctldPort=16817
SlurmdPort=16818
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/spool/%n
SlurmdPidFile=/run/slurm/slurmd-%n.pid
SlurmctldPidFile=/run/slurm/slurmctld.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd-%n.log
ReturnToService=2
JobRequeue=1
NodeName=n1 NodeAddr=127.0.0.1 Port=17001 CPUs=$CPUS State=UNKNOWN
NodeName=n2 NodeAddr=127.0.0.1 Port=17002 CPUs=$CPUS State=UNKNOWN
PartitionName=main Nodes=n1,n2 Default=YES MaxTime=INFINITE State=UP
CONF
  mkdir -p "$STATE/spool/n1" "$STATE/spool/n2"
  slurmctld -i
  slurmd -N n1
  slurmd -N n2
  for _ in $(seq 50); do
    if sinfo -h -o '%t' 2>/dev/null | grep -qx idle && [ "$(sinfo -h -N -o '%t' | grep -c idle)" = 2 ]; then
      return 0
    fi
    sleep 0.2
  done
  echo "local-cluster: nodes did not come up:" >&2
  sinfo -N >&2 || true
  tail -5 /var/log/slurm/slurmctld.log >&2 || true
  return 1
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  *) echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
