#!/bin/sh
# A container's healthcheck (docker-compose.yml): healthy while the service's heartbeat file
# (shared/pipeline/heartbeat.py, at $VBT_HEARTBEAT_FILE) was rewritten within MAX_AGE_S seconds
# and says "ready" or "degraded". The shell, `date` and `stat` only: a few milliseconds, no Python.
# Usage: vbt-healthcheck [MAX_AGE_S]   (default 5)
file=${VBT_HEARTBEAT_FILE:-/tmp/vbt-heartbeat}
max_age_s=${1:-5}
if [ ! -f "$file" ]; then
  echo "no heartbeat at $file"
  exit 1
fi
age_s=$(( $(date +%s) - $(stat -c %Y "$file") ))
if [ "$age_s" -gt "$max_age_s" ]; then
  echo "heartbeat $age_s s old"
  exit 1
fi
read -r state service < "$file"
case "$state" in
  ready|degraded) exit 0 ;;
  *) echo "$service: $state"; exit 1 ;;
esac
