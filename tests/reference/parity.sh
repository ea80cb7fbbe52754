#!/usr/bin/env bash
# Rust vs torch parity of the WHOLE official graph, chained, at one config.
#
#   tests/reference/parity.sh CONFIG [--write-fixtures] [--keep DIR] [--threads N]
#
# 1. uses tests/reference/.venv, or the venv ALIGNDRIVE_REF_VENV names (creates it with the
#    pinned torch stack if missing),
# 2. generates ONE checkpoint of the whole graph with the Rust generator (examples/gen_weights),
# 3. torch, chained on the same 2 frames (0.1 s apart, the ego moving):
#    a. perception: export.py --debug (outputs and per-layer intermediates `f{k}.dbg.*`),
#    b. drive path: export_drive_path.py --perception (features, fusion.*, projection and
#       timestamps from 3a),
#    c. longitudinal: export_longitudinal.py --perception --drive-path (det.*, map.* from 3a,
#       path.step / path.mode_feat from 3b),
#    d. selection + control: export_selection_control.py --longitudinal --drive-path (the first
#       frames from 3b/3c, then the synthetic drive's phases: moving, red light, stuck, creep),
# 4. the Rust comparison of every stage on those exports (examples/parity for perception, the
#    parity tests of the other stages pointed at the exports): every exported key compared,
#    1e-4 x max|expected|, indices and flags exact,
# 5. a summary table (stage, tensors, worst key, worst relative error, verdict) and ONE verdict;
#    exits non-zero if any stage fails.
# --write-fixtures copies the perception inputs/expected into tests/fixtures/<config name>/ (tiny
# only: the committed fixtures of the perception parity test). The other stages' committed tiny
# fixtures come from their exports' synthetic-input modes (see tests/reference/README.md).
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

venv="${ALIGNDRIVE_REF_VENV:-$here/.venv}"
if [[ ! -x "$venv/bin/python" ]]; then
  echo "creating $venv (torch 2.15.0, torchvision 0.29.2)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet torch==2.15.0 torchvision==0.29.2 safetensors numpy mcap==1.6.0
fi
# ONNX Runtime (and onnx, for torch.onnx.export) for bench_perception's trunk + FPN comparison;
# topped up in venvs made before it was added.
if ! "$venv/bin/python" -c "import onnxruntime, onnx" 2>/dev/null; then
  echo "installing onnxruntime 1.31.1, onnx 1.23.2 into $venv" >&2
  "$venv/bin/pip" install --quiet onnxruntime==1.31.1 onnx==1.23.2
fi
export OMP_NUM_THREADS="$threads"

work="${keep:-$(mktemp -d)}"
mkdir -p "$work"
[[ -n "$keep" ]] || trap 'rm -rf "$work"' EXIT

cd "$root"
export CARGO_PROFILE_RELEASE_INCREMENTAL="${CARGO_PROFILE_RELEASE_INCREMENTAL:-true}"
cargo build --release -q -p aligndrive-model --example gen_weights --example parity
./target/release/examples/gen_weights --config "$config" --out "$work/weights.safetensors"
py="$venv/bin/python"
w="$work/weights.safetensors"
echo "== torch: perception" >&2
"$py" "$here/export.py" --config "$config" --weights "$w" --out "$work/fixtures" \
  --threads "$threads" --debug > "$work/export.log"
echo "== torch: drive path (fed by the perception export)" >&2
"$py" "$here/export_drive_path.py" --config "$config" --weights "$w" --out "$work/dp" \
  --perception "$work/fixtures" > "$work/export_drive_path.log"
echo "== torch: longitudinal (fed by the perception and drive-path exports)" >&2
"$py" "$here/export_longitudinal.py" --config "$config" --weights "$w" --out "$work/long" \
  --perception "$work/fixtures" --drive-path "$work/dp" > "$work/export_longitudinal.log"
echo "== torch: selection + control (fed by the longitudinal and drive-path exports)" >&2
"$py" "$here/export_selection_control.py" --out "$work/sc" --longitudinal "$work/long" \
  --drive-path "$work/dp" > "$work/export_selection_control.log"
grep -E '^f[0-9]+ ' "$work/export_selection_control.log" >&2 || true
if [[ $write -eq 1 ]]; then
  dst="$root/tests/fixtures/$(basename "$config" .toml)"
  mkdir -p "$dst"
  cp "$work/fixtures/"{inputs,expected}.safetensors "$dst/"
  echo "perception fixtures written to $dst" >&2
fi

# Rust, stage by stage; each log ends with the stage's worst key.
status=0
run_stage() { # name log command...
  local name="$1" log="$2"
  shift 2
  echo "== rust: $name" >&2
  if "$@" > "$log" 2>&1; then echo "PASS" > "$log.verdict"; else echo "FAIL" > "$log.verdict"; status=1; fi
}
run_stage perception "$work/rust_perception.log" ./target/release/examples/parity \
  --config "$config" --fixtures "$work/fixtures" --weights "$w"
run_stage "drive path" "$work/rust_drive_path.log" env ALIGNDRIVE_DP_PARITY_DIR="$work/dp" \
  ALIGNDRIVE_DP_PARITY_CONFIG="$config" cargo test --release -q -p aligndrive-model \
  --test drive_path_parity -- --nocapture
run_stage longitudinal "$work/rust_longitudinal.log" env LONG_PARITY_CONFIG="$config" \
  LONG_PARITY_DIR="$work/long" LONG_PARITY_CHAINED=1 cargo test --release -q -p aligndrive-model \
  --test longitudinal_parity -- --ignored --nocapture longitudinal_parity_at_another_config
run_stage "selection + control" "$work/rust_selection_control.log" env \
  ALIGNDRIVE_SC_FIXTURES="$work/sc" cargo test --release -q -p aligndrive-model \
  --test selection_control_parity -- --nocapture

# perception: the first row of examples/parity's summary is the worst key.
pworst="$(awk '/^summary:/{getline; print $1, $NF; exit}' "$work/rust_perception.log")"
pcount="$(awk '/^summary:/{print $2; exit}' "$work/rust_perception.log")"
worst_of() { # log -> "count key rel"
  sed -nE 's/^([0-9]+) (tensors|keys) compared.* worst relative error ([0-9.e+-]+) \((.*)\)$/\1 \4 \3/p' "$1" | tail -1
}
{
  printf '%-22s %8s  %-44s %10s  %s\n' stage tensors "worst key" "rel" verdict
  printf '%-22s %8s  %-44s %10s  %s\n' perception "${pcount:-?}" "${pworst% *}" "${pworst##* }" \
    "$(cat "$work/rust_perception.log.verdict")"
  for s in drive_path:"drive path" longitudinal:longitudinal selection_control:"selection + control"; do
    log="$work/rust_${s%%:*}.log"
    read -r n key rel <<< "$(worst_of "$log")" || true
    printf '%-22s %8s  %-44s %10s  %s\n' "${s#*:}" "${n:-?}" "${key:-?}" "${rel:-?}" "$(cat "$log.verdict")"
  done
} | tee "$work/summary.txt"
if [[ $status -ne 0 ]]; then
  echo "verdict: FAIL ($(basename "$config")); logs: $work/rust_*.log" >&2
  [[ -n "$keep" ]] || { for f in "$work"/rust_*.log; do echo "--- $f"; tail -30 "$f"; done; }
  exit 1
fi
echo "verdict: PASS ($(basename "$config"): every stage, every exported key within 1e-4 x max|expected|, indices and flags exact)"
