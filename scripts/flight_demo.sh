#!/usr/bin/env bash
# One-command local closed loop, no PX4 needed: the stand-in MAVLink vehicle (cade-sim vehicle),
# the simulated camera on Zenoh (cade-sim camera) and the live runtime (cade-runtime --zenoh
# --mavsdk) with the shipped bundle, all on loopback; then the flight is scored (cade-sim score).
#
#   scripts/flight_demo.sh [--duration S] [--speedup K] [--difficulty D] [--seed N] [--out DIR]
#                          [--http-port P] [--mav-port P] [--cam-port P] [--zenoh-port P]
#                          [-- extra cade-runtime arguments, e.g. --shield off]
#
# --duration: simulated flight seconds (default 60); --speedup K flies K times faster than real
# time (vehicle, camera and runtime clocks together; default 1). The dashboard is served at
# http://127.0.0.1:8080/ while it flies, with the operator buttons enabled by a fresh token.
# Ctrl-C ends the flight early (hold, clean stop) and still scores it. Exit status: the
# runtime's when it failed, else the score's (0: no violation, 7: violations).
set -euo pipefail
cd "$(dirname "$0")/.."

duration=60 speedup=1 difficulty=medium seed=2021 out=out/flight
http_port=8080 mav_port=14540 cam_port=14550 zenoh_port=7447
usage() { sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --duration) duration="$2"; shift 2 ;;
    --speedup) speedup="$2"; shift 2 ;;
    --difficulty) difficulty="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --http-port) http_port="$2"; shift 2 ;;
    --mav-port) mav_port="$2"; shift 2 ;;
    --cam-port) cam_port="$2"; shift 2 ;;
    --zenoh-port) zenoh_port="$2"; shift 2 ;;
    -h|--help) usage 0 ;;
    --) shift; break ;;
    *) echo "flight_demo.sh: error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

scripts/bootstrap.sh  # runtime only: no torch
bin=.venv/bin
rate=$("$bin/python" -c "import sys; print(20 * float(sys.argv[1]))" "$speedup") || {
  echo "flight_demo.sh: error: --speedup needs a number, got $speedup" >&2; exit 2; }
mkdir -p "$out"
rm -f "$out"/{decisions.jsonl,vehicle.jsonl,summary.json,score.json}
token="$out/control-token"
( umask 077; head -c 24 /dev/urandom | base64 > "$token" )

sims=()
rt_pid=""
cleanup() {
  trap - EXIT INT TERM
  if [ -n "$rt_pid" ]; then
    kill -TERM "$rt_pid" 2>/dev/null || true
    wait "$rt_pid" 2>/dev/null || true
  fi
  for pid in "${sims[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${sims[@]}"; do wait "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT

river=(--difficulty "$difficulty" --seed "$seed")
"$bin/cade-sim" vehicle --connect "udpout:127.0.0.1:$mav_port" \
  --connect "udpout:127.0.0.1:$cam_port" --speedup "$speedup" --log "$out/vehicle.jsonl" \
  "${river[@]}" > "$out/vehicle.log" 2>&1 &
sims+=($!)
"$bin/cade-sim" camera --mavlink "udpin:127.0.0.1:$cam_port" --rate "$rate" \
  --listen "tcp/127.0.0.1:$zenoh_port" --no-multicast "${river[@]}" > "$out/camera.log" 2>&1 &
sims+=($!)
"$bin/cade-runtime" --zenoh --mavsdk "udpin://127.0.0.1:$mav_port" \
  --connect "tcp/127.0.0.1:$zenoh_port" --listen tcp/127.0.0.1:0 --no-multicast \
  --http "127.0.0.1:$http_port" --control-token-file "$token" \
  --sim-world "$difficulty:$seed" --duration "$duration" --time-scale "$speedup" \
  --out "$out" "$@" > "$out/runtime.log" 2>&1 &
rt_pid=$!
# Ctrl-C / SIGTERM: the runtime holds at its position and stops cleanly; the flight is scored.
trap 'echo " stopping the flight"; kill -TERM "$rt_pid" 2>/dev/null || true' INT TERM

url="http://127.0.0.1:$http_port"
echo "flying $duration s (sim) on the $difficulty river $seed, speed-up $speedup"
echo "  dashboard   $url/   (operator token: $token)"
echo "  control     curl -X POST -H \"Authorization: Bearer \$(cat $token)\" $url/control/hold"
echo "  logs        $out/{runtime,vehicle,camera}.log"
progress() {  # one line every 5 s (wall) from /status while the runtime runs
  "$bin/python" - "$url" <<'EOF' 2>/dev/null || true
import json, sys, urllib.request
s = json.load(urllib.request.urlopen(sys.argv[1] + "/status", timeout=2))
src = s.get("source") or {}
loop, tel = src.get("loop") or {}, (src.get("vehicle") or {}).get("pose") or {}
where = f"N {tel['north']:7.1f} E {tel['east']:7.1f} alt {tel['altitude']:4.1f}" if tel else ""
print(f"  {s['mode']:<14} decisions {s['frames_processed']:5d}  waypoints "
      f"{loop.get('waypoints', 0):4d}  {where}")
EOF
}
rc=0
while kill -0 "$rt_pid" 2>/dev/null; do
  sleep 5 &
  wait $! 2>/dev/null || true
  kill -0 "$rt_pid" 2>/dev/null && progress
done
wait "$rt_pid" || rc=$?
rt_pid=""
grep -E '^ticks |error' "$out/runtime.log" | tail -n 3 || true
cleanup
trap - INT TERM

if [ ! -s "$out/decisions.jsonl" ] || ! grep -q '"new_waypoint"' "$out/decisions.jsonl"; then
  echo "flight_demo.sh: error: the runtime made no decision (exit $rc); see $out/runtime.log:" >&2
  tail -n 5 "$out/runtime.log" >&2
  exit $(( rc ? rc : 1 ))
fi
score_rc=0
"$bin/cade-sim" score "$out/decisions.jsonl" "${river[@]}" --json "$out/score.json" \
  || score_rc=$?
echo "outputs in $out/: decisions.jsonl (decision record), summary.json, score.json,"
echo "  vehicle.jsonl (telemetry); replay with: $bin/cade-runtime replay $out/decisions.jsonl"
[ "$rc" -ne 0 ] && exit "$rc"
exit "$score_rc"
