#!/usr/bin/env bash
# Rewrites the seed corpora (fuzz/seeds/TARGET/) and the JSON dictionary (fuzz/seeds/json.dict):
# small files built from tests/data and the formats' own encoders by the test that checks them.
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf fuzz/seeds
POINTD_FUZZ_SEEDS="$PWD/fuzz/seeds" cargo test --locked --test it fuzz_seeds_decode
