#!/usr/bin/env bash
# The contract check, with tools no one here wrote: openapi-spec-validator on the committed spec,
# schemathesis (all phases, --checks all) against a live `pointd serve`, and openapi-typescript +
# tsc on the fixtures in ts/. .ci/run calls it after `cargo test`; it runs alone too.
# Needs python3 (with venv) and node/npm; installs them with apt-get when missing (CI is root).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
here="$root/tests/contract"
cd "$root"
target=${CARGO_TARGET_DIR:-$root/target}

missing=()
command -v python3 >/dev/null || missing+=(python3)
python3 -c 'import ensurepip, venv' 2>/dev/null || missing+=(python3-venv)
command -v npm >/dev/null || missing+=(nodejs npm)
if [ "${#missing[@]}" -gt 0 ]; then
  apt-get update -qq && apt-get install -y -qq "${missing[@]}"
fi

echo "== contract: build"
cargo build --locked --bin pointd
bin="$target/debug/pointd"

# The venv is keyed by the requirements file, so a version bump reinstalls.
venv="$target/contract-venv"
stamp="$venv/.requirements"
if ! cmp -s "$here/requirements.txt" "$stamp" 2>/dev/null; then
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check -r "$here/requirements.txt"
  cp "$here/requirements.txt" "$stamp"
fi

echo "== contract: openapi-spec-validator"
"$venv/bin/openapi-spec-validator" openapi/openapi.json

echo "== contract: openapi-typescript + tsc"
(
  cd "$here/ts"
  npm ci --no-audit --no-fund --loglevel=error
  npm run -s generate
  npm run -s check
  # bad.ts must fail, and on each line after an `expect-error` marker; nowhere else.
  set +e
  out=$(npm run -s check-bad 2>&1)
  rc=$?
  set -e
  if [ "$rc" -eq 0 ]; then
    echo "bad.ts type-checked, but a misspelt kind and a wrongly typed param must not" >&2
    exit 1
  fi
  want=$(grep -n '^// expect-error' bad.ts | cut -d: -f1 | awk '{print $1 + 1}' | sort -u)
  got=$(printf '%s\n' "$out" | sed -n 's/^bad\.ts(\([0-9]*\),.*/\1/p' | sort -u)
  if [ "$want" != "$got" ]; then
    printf 'tsc on bad.ts: errors on lines [%s], expected [%s]:\n%s\n' "$got" "$want" "$out" >&2
    exit 1
  fi
  echo "bad.ts rejected as expected:"
  printf '%s\n' "$out" | sed 's/^/  /'
)

echo "== contract: schemathesis against a live server"
data=$(mktemp -d)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
# With keys on, so that schemathesis's auth checks see every operation refuse a request without
# one (an admin key, so that no operation is out of its reach).
key=$("$bin" keys --data-dir "$data" create --tenant contract --role admin | python3 -c 'import json, sys; print(json.load(sys.stdin)["token"])')
# Small limits keep what the fuzzer posts cheap: a long poll returns within a second, and a job
# (simulate needs no input) stays small and short.
"$bin" serve --auth keys --bind "127.0.0.1:$port" --data-dir "$data" --workers 1 --threads 2 \
  --max-wait-seconds 1 --max-job-points 200000 --max-job-seconds 30 --max-queued-jobs 200 \
  >"$data/server.log" 2>&1 &
server=$!
cleanup() {
  kill "$server" 2>/dev/null || true
  wait "$server" 2>/dev/null || true
  rm -rf "$data"
}
trap cleanup EXIT
base="http://127.0.0.1:$port"
for _ in $(seq 1 100); do
  curl -fsS "$base/v1/health" >/dev/null 2>&1 && break
  kill -0 "$server" 2>/dev/null || { cat "$data/server.log" >&2; exit 1; }
  sleep 0.2
done
curl -fsS "$base/v1/health" >/dev/null

set +e
(cd "$here" && "$venv/bin/schemathesis" --no-color --config-file "$here/schemathesis.toml" run \
  "$base/v1/openapi.json" --url "$base" --header "Authorization: Bearer $key" \
  --phases examples,coverage,fuzzing,stateful --checks all \
  --seed "${SCHEMATHESIS_SEED:-20261218}" --max-examples "${SCHEMATHESIS_MAX_EXAMPLES:-100}" \
  --report junit --report-dir "$target/schemathesis-report")
rc=$?
set -e
if [ "$rc" -ne 0 ]; then
  echo "schemathesis failed (exit $rc); the server log's tail:" >&2
  tail -n 40 "$data/server.log" >&2
  exit "$rc"
fi
echo "contract: 0 schemathesis failures"
