#!/usr/bin/env bash
# Rust vs torch parity of the perception graph at one config.
#
#   tests/reference/parity.sh CONFIG [--write-fixtures] [--keep DIR] [--threads N]
#
# 1. uses tests/reference/.venv (creates it with torch, torchvision, safetensors, numpy if missing),
# 2. generates the weights with the Rust generator (examples/gen_weights),
# 3. runs export.py (torch reference) into a temporary directory,
# 4. runs the Rust comparison (examples/parity), which prints the max abs and relative error of
#    every output and exits non-zero above 1e-4 x max|expected|.
# --write-fixtures also copies inputs/expected into tests/fixtures/<config name>/ (tiny only:
# the committed fixtures of tests/perception_parity.rs).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
[[ $# -ge 1 ]] || { echo "usage: $0 CONFIG [--write-fixtures] [--keep DIR] [--threads N]" >&2; exit 2; }
config="$(cd "$(dirname "$1")" && pwd)/$(basename "$1")"
shift
write=0 keep="" threads=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --write-fixtures) write=1 ;;
    --keep) keep="$2"; shift ;;
    --threads) threads="$2"; shift ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done

venv="$here/.venv"
if [[ ! -x "$venv/bin/python" ]]; then
  echo "creating $venv" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet torch torchvision safetensors numpy
fi

work="${keep:-$(mktemp -d)}"
mkdir -p "$work"
[[ -n "$keep" ]] || trap 'rm -rf "$work"' EXIT

cd "$root"
cargo build --release -q -p aligndrive-model --example gen_weights --example parity
./target/release/examples/gen_weights --config "$config" --out "$work/weights.safetensors"
"$venv/bin/python" "$here/export.py" --config "$config" --weights "$work/weights.safetensors" \
  --out "$work/fixtures" --threads "$threads" > "$work/export.log"
if [[ $write -eq 1 ]]; then
  dst="$root/tests/fixtures/$(basename "$config" .toml)"
  mkdir -p "$dst"
  cp "$work/fixtures/inputs.safetensors" "$work/fixtures/expected.safetensors" "$dst/"
  echo "fixtures written to $dst" >&2
fi
./target/release/examples/parity --config "$config" --fixtures "$work/fixtures" \
  --weights "$work/weights.safetensors"
