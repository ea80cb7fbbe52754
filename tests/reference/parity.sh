#!/usr/bin/env bash
# Rust vs torch parity of the whole graph (perception and planning) at one config.
#
#   tests/reference/parity.sh CONFIG [--write-fixtures] [--keep DIR] [--threads N]
#
# 1. uses tests/reference/.venv (creates it with torch, torchvision, safetensors, numpy if missing),
# 2. generates ONE checkpoint of both stages with the Rust generator (examples/gen_weights),
# 3. runs export.py (torch perception, 2 frames) into a temporary directory,
# 4. runs export_planning.py --perception on torch's perception outputs of the same 2 frames
#    (one consistent scene; the planning comparison is fed torch's perception outputs, so a
#    perception near-tie cannot cascade into planning),
# 5. runs the Rust comparison (examples/parity, both stages from the one checkpoint), which prints
#    the max abs and relative error of every output, a summary (worst per stage, overall worst,
#    verdict), and exits non-zero above 1e-4 x max|expected| or on any index mismatch.
# --write-fixtures also copies inputs/expected/planning_inputs/planning_expected into
# tests/fixtures/<config name>/ (tiny only: the committed fixtures of tests/*_parity.rs).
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
"$venv/bin/python" "$here/export_planning.py" --config "$config" --weights "$work/weights.safetensors" \
  --perception "$work/fixtures" --out "$work/fixtures" | tee "$work/export_planning.log" >&2
if [[ $write -eq 1 ]]; then
  dst="$root/tests/fixtures/$(basename "$config" .toml)"
  mkdir -p "$dst"
  cp "$work/fixtures/"{inputs,expected,planning_inputs,planning_expected}.safetensors "$dst/"
  echo "fixtures written to $dst" >&2
fi
./target/release/examples/parity --config "$config" --fixtures "$work/fixtures" \
  --weights "$work/weights.safetensors"
