#!/usr/bin/env bash
# Survey-scale change detection through the service: upload two epochs, run M3C2 (tiled when an
# epoch is over the tile size), download the result as LAZ. Prints each step's wall time and the
# server's peak RSS (the whole process: uploads, the job and the download).
# Usage: BIN=target/release/pointd benches/m3c2_service.sh EPOCH1.laz EPOCH2.laz [work dir]
#   Epochs from `pointd bench --write-laz eN.laz --sizes 100m --scene street --seed N`.
#   PARAMS overrides the M3C2 params; PORT the port; EXTRA adds `serve` flags.
set -euo pipefail
BIN=${BIN:-target/release/pointd}
E1=$1
E2=$2
WORK=${3:-$(mktemp -d)}
PORT=${PORT:-18931}
PARAMS=${PARAMS:-'{"method": "m3c2", "normalRadius": 0.2, "cylinderRadius": 0.1, "maxDistance": 0.5, "corePoints": {"everyN": 20}}'}
EXTRA=${EXTRA:-}
URL=http://127.0.0.1:$PORT
mkdir -p "$WORK"
/usr/bin/time -v -o "$WORK/server.time" "$BIN" serve --bind "127.0.0.1:$PORT" \
  --data-dir "$WORK/data" --max-job-seconds 86400 $EXTRA >"$WORK/server.log" 2>&1 &
SERVER=$!
# $SERVER is GNU time, which ignores SIGINT: signal the server, its child.
trap 'pkill -P $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -fsS "$URL/v1/health" >/dev/null 2>&1 && break; sleep 0.2; done
now() { date +%s.%N; }
step() { echo "$1: $(echo "$(now) - $2" | bc) s"; }
t=$(now)
ID1=$(curl -fsS --data-binary @"$E1" "$URL/v1/clouds?name=epoch1" | jq -r .id)
step "upload epoch 1 ($(stat -c %s "$E1") bytes)" "$t"
t=$(now)
ID2=$(curl -fsS --data-binary @"$E2" "$URL/v1/clouds?name=epoch2" | jq -r .id)
step "upload epoch 2 ($(stat -c %s "$E2") bytes)" "$t"
t=$(now)
JOB=$(curl -fsS "$URL/v1/jobs" -H 'content-type: application/json' \
  -d "{\"type\": \"changeDetection\", \"inputs\": {\"cloud\": \"$ID2\", \"reference\": \"$ID1\"}, \"params\": $PARAMS}" | jq -r .id)
while :; do
  curl -fsS "$URL/v1/jobs/$JOB?wait=60" >"$WORK/job.json"
  case $(jq -r .status "$WORK/job.json") in succeeded | failed | canceled) break ;; esac
done
step "m3c2 job ($(jq -r .status "$WORK/job.json"))" "$t"
jq '.result.summary | del(.distance.histogram)' "$WORK/job.json"
RESULT=$(jq -r '.result.clouds[0]' "$WORK/job.json")
t=$(now)
curl -fsS "$URL/v1/clouds/$RESULT/data?format=laz" -o "$WORK/m3c2.laz"
step "download as LAZ ($(stat -c %s "$WORK/m3c2.laz") bytes)" "$t"
pkill -INT -P $SERVER
wait $SERVER || true
trap - EXIT
grep -E "Maximum resident|Elapsed" "$WORK/server.time"
