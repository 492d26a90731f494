#!/usr/bin/env bash
# Start a real single-node SLURM cluster on this machine (Debian's slurm-wlm + munge), for the cluster tests
# and for trying `xsection dataset --slurm` locally. Two kinds, since real clusters come in both:
#   scripts/slurm-up.sh                 without job accounting (accounting_storage/none: sacct does not answer)
#   scripts/slurm-up.sh --accounting    with job accounting: slurmdbd on a MariaDB database, sacct answers
# XSECTION_SLURM_ACCOUNTING=1 means --accounting. Idempotent: does nothing if a cluster of that kind already
# answers; switching kinds rewrites slurm.conf and restarts the SLURM daemons (the queue must be empty), and the
# kind without accounting stops the slurmdbd and MariaDB this script started. Prints one line on success; on
# failure it says what failed and shows the end of the log to read.
set -euo pipefail

accounting=${XSECTION_SLURM_ACCOUNTING:-0}
for arg in "$@"; do
  case $arg in
    --accounting) accounting=1 ;;
    --no-accounting) accounting=0 ;;
    -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
    *) echo "slurm-up: unknown option '$arg' (--accounting or --no-accounting)" >&2; exit 2 ;;
  esac
done
if [ "$accounting" = 1 ]; then
  storage=accounting_storage/slurmdbd; kind="with job accounting (slurmdbd)"
else
  storage=accounting_storage/none; kind="without job accounting"
fi
logs=/var/log/slurm
mkdir -p "$logs"
trap 'echo "slurm: scripts/slurm-up.sh failed at line $LINENO (logs in $logs/)" >&2' ERR

fail() {  # fail MESSAGE [LOG...]: the message, then the end of each log that exists
  echo "slurm: $1" >&2; shift
  for f in "$@"; do
    if [ -s "$f" ]; then echo "--- last lines of $f:" >&2; tail -n 15 "$f" >&2; fi
  done
  exit 1
}
running_storage() { { scontrol show config 2>/dev/null || true; } | awk -F' *= *' '$1 == "AccountingStorageType" {print $2}'; }
node_state() { sinfo -h -o %T 2>/dev/null | head -n1 || true; }
accounting_answers() { sacct --noheader -X --starttime now >/dev/null 2>&1; }
up_as_asked() {
  case "$(node_state)" in idle|mixed|allocated) ;; *) return 1 ;; esac
  [ "$(running_storage)" = "$storage" ] || return 1
  [ "$(scontrol show config 2>/dev/null | awk '$1 == "KillWait" {print $3}')" = 5 ] || return 1  # older slurm.conf
  [ "$accounting" = 0 ] || accounting_answers
}
wait_for() {  # wait_for SECONDS COMMAND...: poll once a second until the command succeeds
  local n=$1; shift
  for _ in $(seq 1 "$n"); do "$@" && return 0; sleep 1; done
  return 1
}
gone() { ! pgrep -x "$1" >/dev/null; }

if up_as_asked; then echo "slurm: already up, $kind"; exit 0; fi

packages=(slurm-wlm munge)
[ "$accounting" = 1 ] && packages+=(slurmdbd slurm-wlm-mysql-plugin mariadb-server)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f '${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  apt_log=$logs/slurm-up-apt.log
  install() { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >>"$apt_log" 2>&1; }
  install || { apt-get update -qq >>"$apt_log" 2>&1 && install; } || fail "could not install ${missing[*]}" "$apt_log"
fi
host=$(hostname -s)
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))

# munge: authentication between the SLURM daemons
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
[ -s /etc/munge/munge.key ] || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 0700 /etc/munge && chmod 0400 /etc/munge/munge.key
pgrep -x munged >/dev/null || runuser -u munge -- /usr/sbin/munged

mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd
if [ "$accounting" = 1 ]; then
  acct_conf="AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
JobAcctGatherType=jobacct_gather/linux"
else
  acct_conf="AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none"
fi
new_conf=$(cat <<CONF
ClusterName=xsection
SlurmctldHost=${host}
SlurmUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=${logs}/slurmctld.log
SlurmdLogFile=${logs}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
# A cancelled step gets SIGTERM, then SIGKILL this many seconds later (default 30): short, so that a task
# killed hard (the cluster tests) dies at once on any machine instead of finishing its work in the grace time.
KillWait=5
${acct_conf}
NodeName=${host} CPUs=${cpus} RealMemory=${mem} State=UNKNOWN
PartitionName=main Nodes=${host} Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
CONF
)
# The accounting storage of a running slurmctld (and slurmd's gatherer) change only with a restart, which
# must not take queued jobs with it; the check comes before slurm.conf changes, so a refusal leaves it as it was.
restart=0
[ "$new_conf" != "$(cat /etc/slurm/slurm.conf 2>/dev/null)" ] && restart=1
running=$(running_storage)
[ -n "$running" ] && [ "$running" != "$storage" ] && restart=1
if [ "$restart" = 1 ] && ! { gone slurmctld && gone slurmd; }; then
  queued=$(squeue -h 2>/dev/null | wc -l || echo 0)
  [ "$queued" = 0 ] || fail "$queued job(s) in the queue; cancel them or let them end before switching the cluster kind"
fi
if [ "$new_conf" != "$(cat /etc/slurm/slurm.conf 2>/dev/null)" ]; then
  printf '%s\n' "$new_conf" > /etc/slurm/slurm.conf.new && mv /etc/slurm/slurm.conf.new /etc/slurm/slurm.conf
fi
if [ "$restart" = 1 ] && ! { gone slurmctld && gone slurmd; }; then
  scontrol shutdown >/dev/null 2>&1 || true
  wait_for 30 gone slurmctld || fail "slurmctld did not stop" "$logs/slurmctld.log"
  wait_for 30 gone slurmd || fail "slurmd did not stop" "$logs/slurmd.log"
fi

if [ "$accounting" = 1 ]; then
  # MariaDB: the accounting database. The pid in mariadb-by-slurm-up marks a server this script started (and
  # may stop again); a server that was already running is used and left alone.
  db_log=$logs/mariadb.log
  mkdir -p /run/mysqld && chown mysql:mysql /run/mysqld
  touch "$db_log" && chown mysql:mysql "$db_log"
  if ! mariadb-admin --silent ping >/dev/null 2>&1; then
    if [ ! -d /var/lib/mysql/mysql ]; then
      mariadb-install-db --user=mysql --datadir=/var/lib/mysql >>"$db_log" 2>&1 || fail "mariadb-install-db failed" "$db_log"
    fi
    setsid /usr/sbin/mariadbd --user=mysql --log-error="$db_log" </dev/null >>"$db_log" 2>&1 &
    db_pid=$!
    echo "$db_pid" > /run/mysqld/mariadb-by-slurm-up
    db_up() { mariadb-admin --silent ping >/dev/null 2>&1; }
    up_or_dead() { db_up || ! kill -0 "$db_pid" 2>/dev/null; }  # a server that exits will not come up
    wait_for 60 up_or_dead && db_up || fail "MariaDB did not start" "$db_log"
  fi
  # The database password lives only in slurmdbd.conf (root-only); made once, kept across runs.
  dbd_conf=/etc/slurm/slurmdbd.conf
  pass=$(awk -F= '$1 == "StoragePass" {print $2}' "$dbd_conf" 2>/dev/null || true)
  [ -n "$pass" ] || pass=$(head -c 24 /dev/urandom | base64 | tr -dc 'A-Za-z0-9')
  mariadb -e "CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '${pass}';
              ALTER USER 'slurm'@'localhost' IDENTIFIED BY '${pass}';
              GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';" || fail "could not create the database user" "$db_log"
  (umask 077; cat > "$dbd_conf.new" <<CONF
AuthType=auth/munge
DbdHost=localhost
SlurmUser=root
LogFile=${logs}/slurmdbd.log
PidFile=/run/slurmdbd.pid
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=slurm
StoragePass=${pass}
StorageLoc=slurm_acct_db
CONF
  )
  if cmp -s "$dbd_conf.new" "$dbd_conf"; then rm "$dbd_conf.new"; else
    mv "$dbd_conf.new" "$dbd_conf"
    if ! gone slurmdbd; then pkill -F /run/slurmdbd.pid slurmdbd; wait_for 30 gone slurmdbd || fail "slurmdbd did not stop" "$logs/slurmdbd.log"; fi
  fi
  gone slurmdbd && { /usr/sbin/slurmdbd || fail "slurmdbd did not start" "$logs/slurmdbd.log"; }
  wait_for 60 sacctmgr --noheader list cluster >/dev/null 2>&1 || fail "slurmdbd does not answer" "$logs/slurmdbd.log" "$db_log"
  # slurmctld records jobs only for a cluster the database knows.
  if ! sacctmgr --noheader --parsable2 list cluster format=cluster 2>/dev/null | grep -qx xsection; then
    sacctmgr --immediate add cluster xsection >/dev/null || fail "sacctmgr could not register the cluster" "$logs/slurmdbd.log"
  fi
fi

gone slurmctld && /usr/sbin/slurmctld
gone slurmd && /usr/sbin/slurmd
node_up() {
  case "$(node_state)" in
    idle|mixed|allocated) return 0 ;;
    down*|drain*) scontrol update nodename="$host" state=resume >/dev/null 2>&1 || true ;;
  esac
  return 1
}
wait_for 60 node_up || fail "the node did not become idle ($(node_state))" "$logs/slurmctld.log" "$logs/slurmd.log"
[ "$(running_storage)" = "$storage" ] || fail "slurmctld runs with $(running_storage), not $storage" "$logs/slurmctld.log"
if [ "$accounting" = 1 ]; then
  registered() { [ -n "$(sacctmgr --noheader --parsable2 list cluster xsection format=controlhost 2>/dev/null)" ]; }
  wait_for 60 accounting_answers || fail "sacct does not answer" "$logs/slurmdbd.log"
  wait_for 60 registered || fail "slurmctld did not register with slurmdbd" "$logs/slurmctld.log" "$logs/slurmdbd.log"
else
  # Nothing of the accounting kind keeps running beside a cluster without accounting.
  if ! gone slurmdbd; then pkill -F /run/slurmdbd.pid slurmdbd || true; wait_for 30 gone slurmdbd || fail "slurmdbd did not stop" "$logs/slurmdbd.log"; fi
  marker=/run/mysqld/mariadb-by-slurm-up
  if [ -s "$marker" ] && pgrep -F "$marker" -x mariadbd >/dev/null; then
    mariadb-admin shutdown >/dev/null 2>&1 || pkill -F "$marker" -x mariadbd || true
    wait_for 60 gone mariadbd || fail "MariaDB did not stop" "$logs/mariadb.log"
  fi
  rm -f "$marker"
fi
echo "slurm: up, $kind ($host, $cpus CPUs)"
