#!/usr/bin/env bash
# A large LAZ upload through the service: writes a survey-like LAZ (`pointd bench --write-laz`,
# streaming), starts `pointd serve` on a fresh data directory, uploads the file with curl (streamed,
# with a Content-Length), and reports the wall time, the server's peak RSS (VmHWM) and the record.
# Usage: POINTS=250m BIN=target/release/pointd benches/ingest_rss.sh [work dir]
set -euo pipefail
POINTS=${POINTS:-250m}
BIN=${BIN:-target/release/pointd}
PORT=${PORT:-18080}
WORK=${1:-$(mktemp -d)}
mkdir -p "$WORK"
if [ ! -f "$WORK/survey-$POINTS.laz" ]; then
  "$BIN" bench --write-laz "$WORK/survey-$POINTS.laz" --sizes "$POINTS"
fi
rm -rf "$WORK/data"
POINTD_LOG=warn "$BIN" serve --data-dir "$WORK/data" --bind "127.0.0.1:$PORT" &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$PORT/v1/health" >/dev/null && break
  sleep 0.1
done
grep VmHWM /proc/$PID/status | sed 's/^/before upload: /'
start=$(date +%s.%N)
curl -sS -X POST -H 'Content-Type: application/octet-stream' -T "$WORK/survey-$POINTS.laz" \
  "http://127.0.0.1:$PORT/v1/clouds?name=survey" >"$WORK/record.json"
end=$(date +%s.%N)
echo "file: $(stat -c %s "$WORK/survey-$POINTS.laz") bytes"
echo "upload + scan: $(echo "$end - $start" | bc) s"
grep VmHWM /proc/$PID/status | sed 's/^/after upload: /'
head -c 600 "$WORK/record.json"; echo
