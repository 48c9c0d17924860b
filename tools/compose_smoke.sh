#!/usr/bin/env bash
# The compose demo, end to end: build the image, run `docker compose up` until it ends by itself,
# then check what it left. Exits non-zero on any failure, saying which check failed.
#
#   tools/compose_smoke.sh            (from anywhere; it works in the repository's root)
#
# Environment (all optional):
#   BASE              the base image (default python:3.11-slim; offline: a local one, docs/deploy.md)
#   TORCH_FIND_LINKS  a folder holding the CPU torch wheel: copied into deploy/wheels/ (git ignores
#                     it) and installed from there with no index
#   TORCH_INDEX_URL   where torch comes from otherwise (default PyTorch's CPU wheel index)
#   SMOKE_TIMEOUT_S   how long `up` may take before it counts as not ending (default 1500)
#   SMOKE_MAX_MB_PER_S the recording's largest size per second of run (default 2)
#
# Checks: (1) the image builds and `up` ends by itself within SMOKE_TIMEOUT_S; (2) its exit status
# (--exit-code-from referee) is the referee's verdict, 0 (the contour completed), as the recording's
# report says; (3) every
# container exited, none restarted, none logged "code generation off" (the compiled fast path);
# (4) every service was healthy in its last checks, and a healthcheck costs at most 50 ms; (5) the
# recording ended cleanly (summary and footer), holds the referee's report and the build's commit,
# and is at most SMOKE_MAX_MB_PER_S per second of run; (6) `vbt report` reads it (summary.json).
set -uo pipefail
cd "$(dirname "$0")/.."
project="vbt-smoke-$$"
timeout_s=${SMOKE_TIMEOUT_S:-1500}
max_mb_per_s=${SMOKE_MAX_MB_PER_S:-2}
out=runs/compose
log=runs/compose-smoke.log
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
dc() { "${compose[@]}" -p "$project" "$@"; }
fail() { echo "compose_smoke: FAILED: $*" >&2; exit 1; }
failures=0
check_failed() { echo "compose_smoke: FAILED: $*" >&2; failures=$((failures + 1)); }
cleanup() { dc down --remove-orphans >/dev/null 2>&1 || true; }
trap cleanup EXIT

export BASE=${BASE:-python:3.11-slim}
export VBT_GIT_COMMIT
VBT_GIT_COMMIT=$(git rev-parse HEAD 2>/dev/null || echo unknown)
if [ -n "${TORCH_FIND_LINKS:-}" ]; then
  wheel=$(ls "$TORCH_FIND_LINKS"/torch-2.13.0*.whl 2>/dev/null | head -n 1)
  [ -n "$wheel" ] || fail "no torch-2.13.0 wheel in TORCH_FIND_LINKS=$TORCH_FIND_LINKS"
  cp -u "$wheel" deploy/wheels/
  export TORCH_WHEELS=deploy/wheels
fi

mkdir -p runs "$out"
# The bus's passwords, compose's secret vbt_credentials (access control): made once, kept after.
vbt=$(command -v vbt || echo .venv/bin/vbt)
[ -f deploy/credentials ] || "$vbt" credentials create deploy/credentials --config config/compose.toml \
  || fail "cannot make deploy/credentials"
rm -rf runs/compose-smoke-health-*.json runs/compose-smoke-info.json runs/compose-smoke-report  # an earlier run's
before=$(ls "$out"/*.mcap 2>/dev/null | sort)
echo "compose_smoke: building (BASE=$BASE${TORCH_WHEELS:+, torch from $TORCH_WHEELS}, commit $VBT_GIT_COMMIT)"
# One build: every service runs the same image (vbt-mpc:latest), so the router's build is theirs.
dc build router >"$log" 2>&1 || { tail -n 30 "$log" >&2; fail "the image did not build (log: $log)"; }

echo "compose_smoke: docker compose up (at most $timeout_s s)"
t0=$(date +%s)
timeout "$timeout_s" "${compose[@]}" -p "$project" up --no-build --exit-code-from referee --no-color >>"$log" 2>&1
rc=$?
wall_s=$(( $(date +%s) - t0 ))
echo "compose_smoke: up ended after $wall_s s with exit status $rc"
[ "$rc" -ne 124 ] || fail "up did not end by itself within $timeout_s s (log: $log)"

# (3) every container exited, none restarted, none took the slow path.
for c in $(dc ps -q); do
  name=$(docker inspect -f '{{.Name}}' "$c")
  state=$(docker inspect -f '{{.State.Status}} {{.RestartCount}}' "$c")
  [ "${state%% *}" = exited ] || check_failed "$name is ${state%% *}, not exited"
  [ "${state##* }" = 0 ] || check_failed "$name restarted ${state##* } times"
  # (4) the healthchecks: at least one success, each at most 50 ms.
  docker inspect -f '{{json .State.Health}}' "$c" >"runs/compose-smoke-health-${name#/}.json"
done
grep -q "code generation off" "$log" && check_failed "a service logged \"code generation off\" (log: $log)"
referee=$(dc ps -q referee)
verdict=$(docker inspect -f '{{.State.ExitCode}}' "$referee")
[ "$rc" = "$verdict" ] || check_failed "up's exit status $rc is not the referee's $verdict"
[ "$verdict" = 0 ] || check_failed "the referee's verdict is $verdict: the contour was not completed (its reason below)"

after=$(ls "$out"/*.mcap 2>/dev/null | sort)
recording=$(comm -13 <(echo "$before") <(echo "$after") | tail -n 1)
[ -n "$recording" ] || fail "no new recording in $out ($failures other check(s) failed)"
echo "compose_smoke: recording $recording ($(du -h "$recording" | cut -f1))"

# (2), (4), (5), (6) with the image's own tools: `vbt info`, `vbt report`, and a check of their JSON.
docker run --rm -i -v "$PWD/runs:/opt/vbt/runs" --entrypoint sh vbt-mpc:latest -c "
  vbt info --json '$recording' > runs/compose-smoke-info.json &&
  vbt report '$recording' --out runs/compose-smoke-report > /dev/null &&
  python - '$verdict' '$VBT_GIT_COMMIT' '$max_mb_per_s' runs/compose-smoke-health-*.json" <<'PY' \
  || check_failed "the recording's checks (above)"
import json, sys
from datetime import datetime
verdict, commit, max_mb_per_s, health_files = int(sys.argv[1]), sys.argv[2], float(sys.argv[3]), sys.argv[4:]
problems = []
info = json.load(open("runs/compose-smoke-info.json"))
if not info["ending"]["clean"]:
    problems.append(f"the recording did not end cleanly: {info['ending']['detail']}")
meta = {name: record.get("value") for name, record in info["metadata"].items()}  # {"value": text} each
if meta.get("git_commit") != commit:
    problems.append(f"the recording's git_commit is {meta.get('git_commit')!r}, not {commit!r}")
topics = {c["topic"]: c["messages"] for c in info["channels"]}
if not any(t.endswith("/referee/report") and n > 0 for t, n in topics.items()):
    problems.append("no referee report in the recording")
span_s = (info["end_ns"] - info["start_ns"]) / 1e9 if info["end_ns"] and info["start_ns"] else 0.0
size = info["size_bytes"]
rate = size / span_s / 1e6 if span_s > 0 else float("inf")
print(f"compose_smoke: recording {size / 1e6:.1f} MB over {span_s:.1f} s of run: {rate:.2f} MB/s")
if rate > max_mb_per_s:
    problems.append(f"the recording is {rate:.2f} MB per second of run, above {max_mb_per_s}")
summary = json.load(open("runs/compose-smoke-report/summary.json"))
end_reasons = [t["end_reason"] for t in summary["trials"]]
print(f"compose_smoke: the report says {end_reasons}; the referee exited {verdict}")
if len(end_reasons) != 1 or (end_reasons[0] == "completed") != (verdict == 0):
    problems.append(f"the verdict {verdict} does not match the report's {end_reasons}")
for name in health_files:
    health = json.load(open(name))
    if not health:
        continue  # a container without a healthcheck
    runs = health.get("Log") or []
    ok = [h for h in runs if h["ExitCode"] == 0]
    def ms(h):
        a, b = (datetime.fromisoformat(h[k][:26].rstrip("Z")) for k in ("Start", "End"))
        return (b - a).total_seconds() * 1e3
    slowest = max((ms(h) for h in runs), default=0.0)
    print(f"compose_smoke: {name}: {len(ok)}/{len(runs)} of the last healthchecks passed, "
          f"slowest {slowest:.0f} ms with docker's exec")
    if not ok:
        problems.append(f"{name}: not healthy in its last {len(runs)} checks")
# The check's own cost, without docker's exec: 20 runs on a fresh heartbeat, the slowest.
import os, subprocess, time
os.environ["VBT_HEARTBEAT_FILE"] = "/tmp/vbt-heartbeat"
open("/tmp/vbt-heartbeat", "w").write("ready smoke\n")
costs = []
for _ in range(20):
    t = time.perf_counter()
    code = subprocess.run(["vbt-healthcheck", "5"]).returncode
    costs.append((time.perf_counter() - t) * 1e3)
    if code != 0:
        problems.append("the healthcheck fails on a fresh heartbeat")
        break
print(f"compose_smoke: the healthcheck's own cost: median {sorted(costs)[len(costs) // 2]:.1f} ms, slowest {max(costs):.1f} ms")
if max(costs) > 50:
    problems.append(f"a healthcheck took {max(costs):.0f} ms (at most 50)")
for p in problems:
    print(f"compose_smoke: {p}", file=sys.stderr)
sys.exit(1 if problems else 0)
PY
[ "$failures" = 0 ] || { echo "compose_smoke: $failures check(s) failed (log: $log)" >&2; exit 1; }
echo "compose_smoke: passed (verdict $verdict)"
