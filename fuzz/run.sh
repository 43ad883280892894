#!/usr/bin/env bash
# Runs one fuzz target for SECONDS: fuzz/run.sh TARGET SECONDS [more libFuzzer flags].
# The grown corpus stays in fuzz/corpus/TARGET (not committed); it starts from fuzz/seeds/TARGET
# and the saved crash inputs in tests/data/fuzz/TARGET. A crash, a leak, an input slower than
# 10 s, an allocation over 512 MiB or an RSS over 512 MiB stops the run with a non-zero status and
# leaves the input in fuzz/artifacts/TARGET/.
set -euo pipefail
cd "$(dirname "$0")/.."
target=$1
seconds=$2
shift 2
dict=()
case $target in
  job_params | pipeline) dict=(-dict=fuzz/seeds/json.dict) ;;
esac
mkdir -p "fuzz/corpus/$target" "tests/data/fuzz/$target"
# ASan keeps freed memory in a quarantine (256 MB by default) to catch use after free; that counts
# towards the RSS limit although no input holds it: a `las` run, whose inputs each decode a few
# times, went over 512 MB with 31 MB live and 254 MB quarantined. 64 MB still catches a use soon
# after the free, and lets the RSS limit see what inputs hold.
export ASAN_OPTIONS="${ASAN_OPTIONS:+$ASAN_OPTIONS:}quarantine_size_mb=64"
# Debug assertions and overflow checks come from fuzz/Cargo.toml's release profile (on, except in
# the `laz` crate: see there). `-O` keeps cargo-fuzz from adding `-Cdebug-assertions` to RUSTFLAGS
# (it does unless -O is given), which would override the profile for every crate.
exec cargo +nightly fuzz run -O "$target" \
  "fuzz/corpus/$target" "fuzz/seeds/$target" "tests/data/fuzz/$target" -- \
  -max_total_time="$seconds" -rss_limit_mb=512 -malloc_limit_mb=512 -max_len=16384 \
  -timeout=10 -print_final_stats=1 "${dict[@]}" "$@"
