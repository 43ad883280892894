#!/usr/bin/env bash
# Peak RSS per point of `pointd run` for the jobs of issue #11 §2, on the bench's street-like cloud
# (`pointd bench --out-dir` writes lidar_N.ply: f32 x y z + f32 intensity, 16 B/point on disk, and
# 28 B/point decoded: f64 positions + f32 intensity). c2c and m3c2 compare it with a second seed.
# Usage: SIZE=10m BIN=target/release/pointd benches/memory_per_point.sh [work dir]
set -euo pipefail
SIZE=${SIZE:-10m}
BIN=${BIN:-target/release/pointd}
WORK=${1:-$(mktemp -d)}
mkdir -p "$WORK/a" "$WORK/b"
[ -f "$WORK/a/lidar_"*.ply ] 2>/dev/null || "$BIN" bench --sizes "$SIZE" --only ply-read-binary --repeat 1 --out-dir "$WORK/a" >/dev/null
[ -f "$WORK/b/lidar_"*.ply ] 2>/dev/null || "$BIN" bench --sizes "$SIZE" --only ply-read-binary --repeat 1 --seed 43 --out-dir "$WORK/b" >/dev/null
A=$(ls "$WORK"/a/lidar_*.ply); B=$(ls "$WORK"/b/lidar_*.ply)
N=$(head -c 400 "$A" | grep -a 'element vertex' | awk '{print $3}')
run() { # name, job json, extra args
  echo "$2" >"$WORK/$1.json"
  /usr/bin/time -f '%M %e' -o "$WORK/$1.time" "$BIN" run --job "$WORK/$1.json" --input "$A" \
    --output "$WORK/$1.out.ply" ${3:-} >/dev/null 2>"$WORK/$1.err" || { echo "$1 failed: $(tail -2 "$WORK/$1.err")"; return; }
  read -r kb secs <"$WORK/$1.time"
  echo "$1 $N points: peak RSS $((kb / 1024)) MiB, $(echo "scale=1; $kb * 1024 / $N" | bc) B/point, $secs s"
}
run voxel '{"type": "downsample", "params": {"voxelSize": 0.1}}'
run statisticalOutlier '{"type": "filter", "params": {"method": "statisticalOutlier"}}'
run radiusOutlier '{"type": "filter", "params": {"method": "radiusOutlier", "nbPoints": 5, "radius": 0.1}}'
run dbscan '{"type": "segment", "params": {"method": "dbscan", "eps": 0.1, "minPoints": 10}}'
run normals '{"type": "features", "params": {"features": ["normals"]}}'
run ground '{"type": "ground", "params": {}}'
run c2c '{"type": "changeDetection", "params": {"method": "c2c"}}' "--reference $B"
run m3c2 '{"type": "changeDetection", "params": {"method": "m3c2", "normalRadius": 0.5, "cylinderRadius": 0.3, "maxDistance": 1.0, "corePoints": {"everyN": 10}}}' "--reference $B"
