#!/usr/bin/env bash
# Rust vs torch parity of the perception graph (the official perception half) at one config.
#
#   tests/reference/parity.sh CONFIG [--write-fixtures] [--keep DIR] [--threads N]
#
# 1. uses tests/reference/.venv (creates it with the pinned torch stack if missing),
# 2. generates ONE checkpoint of every head with the Rust generator (examples/gen_weights),
# 3. runs export.py --debug (torch perception, 2 frames 0.1 s apart, the ego moving) into a
#    temporary directory: outputs and per-layer intermediates (`f{k}.dbg.*`),
# 4. runs the Rust comparison (examples/parity), which prints the max abs and relative error of
#    every exported key, a summary and the verdict, and exits non-zero above 1e-4 x max|expected|,
#    on any index mismatch, or on any exported key it did not compare.
# --write-fixtures also copies inputs/expected into tests/fixtures/<config name>/ (tiny only: the
# committed fixtures of the Rust parity test).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
[[ $# -ge 1 ]] || { echo "usage: $0 CONFIG [--write-fixtures] [--keep DIR] [--threads N]" >&2; exit 2; }
config="$(cd "$(dirname "$1")" && pwd)/$(basename "$1")"
shift
write=0 keep="" threads=1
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
  echo "creating $venv (torch 2.15.0, torchvision 0.29.2)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet torch==2.15.0 torchvision==0.29.2 safetensors numpy
fi
export OMP_NUM_THREADS="$threads"

work="${keep:-$(mktemp -d)}"
mkdir -p "$work"
[[ -n "$keep" ]] || trap 'rm -rf "$work"' EXIT

cd "$root"
cargo build --release -q -p aligndrive-model --example gen_weights --example parity
./target/release/examples/gen_weights --config "$config" --out "$work/weights.safetensors"
"$venv/bin/python" "$here/export.py" --config "$config" --weights "$work/weights.safetensors" \
  --out "$work/fixtures" --threads "$threads" --debug > "$work/export.log"
# Planning half (rewritten on the dp / long / ctrl branches), chained here on torch's perception
# outputs of the same frames (`export.perception_outputs`) once their exports exist:
#   - drive path:    `f{k}.drive_path.*` from fusion.* / det.* / map.* / features
#   - longitudinal:  `f{k}.longitudinal.*` from the drive-path export
#   - selection:     `f{k}.selection.*` from the longitudinal export
if [[ $write -eq 1 ]]; then
  dst="$root/tests/fixtures/$(basename "$config" .toml)"
  mkdir -p "$dst"
  cp "$work/fixtures/"{inputs,expected}.safetensors "$dst/"
  echo "fixtures written to $dst" >&2
fi
./target/release/examples/parity --config "$config" --fixtures "$work/fixtures" \
  --weights "$work/weights.safetensors"
