#!/usr/bin/env bash
# Tiled against whole `pointd run` of the tileable jobs on one input: wall time, peak RSS, tile
# count and decode passes, and whether the two results are byte-identical.
# Usage: BIN=target/release/pointd TILE_POINTS=2000000 benches/tiled.sh INPUT [work dir]
#   INPUT: any cloud file (e.g. `pointd bench --write-laz street.laz --sizes 10m --scene street`,
#   or the bench's lidar_N.ply from `pointd bench --out-dir`).
#   WHOLE=0 skips the whole runs (inputs too large to hold); JOBS="voxel sor" picks jobs (also normals, normalsknn, dbscan, ground).
set -euo pipefail
BIN=${BIN:-target/release/pointd}
IN=$1
WORK=${2:-$(mktemp -d)}
TILE_POINTS=${TILE_POINTS:-2000000}
WHOLE=${WHOLE:-1}
JOBS=${JOBS:-voxel sor ror}
EXTRA=${EXTRA:-}
mkdir -p "$WORK"
declare -A JOB=(
  [voxel]='{"type": "downsample", "params": {"voxelSize": 0.1}}'
  [sor]='{"type": "filter", "params": {"method": "statisticalOutlier"}}'
  [ror]='{"type": "filter", "params": {"method": "radiusOutlier", "nbPoints": 5, "radius": 0.1}}'
  [normals]='{"type": "features", "params": {"features": ["normals", "curvature"], "radius": 0.2, "maxNn": 30}}'
  [normalsknn]='{"type": "features", "params": {"features": ["normals", "curvature"], "maxNn": 20}}'
  [dbscan]='{"type": "segment", "params": {"method": "dbscan", "eps": 0.2, "minPoints": 10}}'
  [ground]='{"type": "ground", "params": {}}'
)
one() { # name, mode (whole|tiled), extra args
  local name=$1 mode=$2
  echo "${JOB[$name]}" >"$WORK/$name.json"
  local tp=$((1 << 60))
  [ "$mode" = tiled ] && tp=$TILE_POINTS
  /usr/bin/time -f '%M %e' -o "$WORK/$name.$mode.time" "$BIN" run --job "$WORK/$name.json" \
    --input "$IN" --output "$WORK/$name.$mode.ply" --quiet --tile-points "$tp" --scratch "$WORK" \
    $EXTRA >"$WORK/$name.$mode.json" 2>"$WORK/$name.$mode.err" || {
    echo "$name $mode failed: $(tail -2 "$WORK/$name.$mode.err")"; return 1; }
  read -r kb secs <"$WORK/$name.$mode.time"
  local n tiles passes
  n=$(jq .inputPoints "$WORK/$name.$mode.json")
  tiles=$(jq .tiles "$WORK/$name.$mode.json")
  passes=$(jq '.inputPasses // 1' "$WORK/$name.$mode.json")
  echo "$name $mode: $n points, $tiles tiles, $passes passes, ${secs} s, $(echo "scale=2; $n / $secs / 1000000" | bc) M points/s, peak RSS $((kb / 1024)) MiB ($(echo "scale=1; $kb * 1024 / $n" | bc) B/point)"
}
for j in $JOBS; do
  [ "$WHOLE" = 1 ] && one "$j" whole
  one "$j" tiled
  if [ "$WHOLE" = 1 ]; then
    cmp -s "$WORK/$j.whole.ply" "$WORK/$j.tiled.ply" && echo "$j: tiled and whole results are byte-identical" || echo "$j: RESULTS DIFFER"
  fi
  rm -f "$WORK/$j.whole.ply"
done
