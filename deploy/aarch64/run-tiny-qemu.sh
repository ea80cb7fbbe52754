#!/usr/bin/env bash
# Runs the aarch64 build of the tiny pipeline end to end under user-mode QEMU on an x86 host:
# the launcher under qemu-aarch64 starts its six processes through the process table's runner
# ([runtime.processes] runner = ["qemu-aarch64", "-L", SYSROOT]; binfmt_misc is not needed),
# a frame goes through all of them, and the run stops cleanly. Then the tiny parity fixtures
# of the model run under QEMU (`cargo test --target`, runner in .cargo/config.toml).
#
# Needs: gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user (apt), the rustup target
# aarch64-unknown-linux-gnu, and the cross build:
#   cargo build --release -p aligndrive-services --target aarch64-unknown-linux-gnu
# Usage: deploy/aarch64/run-tiny-qemu.sh [--parity]
set -euo pipefail
cd "$(dirname "$0")/../.."
T=aarch64-unknown-linux-gnu
SYSROOT=/usr/aarch64-linux-gnu
BIN=target/$T/release
command -v qemu-aarch64 >/dev/null || { echo "qemu-aarch64 not found: apt-get install qemu-user" >&2; exit 1; }
[ -x "$BIN/aligndrive" ] || { echo "$BIN/aligndrive not built: cargo build --release -p aligndrive-services --target $T" >&2; exit 1; }

work=$(mktemp -d /tmp/aligndrive-qemu.XXXXXX)
trap 'rm -rf "$work"' EXIT
tag="q$$"
# config/tiny.toml with this run's prefixes, the runner, and a camera slow enough for emulation
# (perception takes ~3 s a frame under QEMU): budgets, deadlines and the heartbeat scaled to
# match. Plans older than the horizon are still refused, so control may stay in its safe stop:
# this run checks that every process runs and frames go through, not the driving.
python3 - "$work/qemu.toml" "$tag" "$SYSROOT" <<'PY'
import re, sys
out, tag, sysroot = sys.argv[1:]
# Section by section: {section: {key: value}} replaces the value of an existing key.
edits = {
    "runtime": {"frame_hz": "0.5", "ready_timeout_ms": "300000",
                "heartbeat_timeout_ms": "120000", "drain_ms": "60000",
                "stop_grace_ms": "20000"},
    "runtime.safe_stop": {"hold_ms": "300"},
}
for st in ["sensor", "perception", "drive_path", "control", "vehicle"]:
    edits[f"runtime.stages.{st}"] = {"budget_ms": "20000", "deadline_ms": "30000",
                                     "max_age_ms": "30000"}
# The plan's deadline and age stay within the plan horizon (3000 ms) minus the hold, and the
# deadline above the camera period (2000 ms): Config::validate checks both.
edits["runtime.stages.longitudinal"] = {"budget_ms": "20000", "deadline_ms": "2700",
                                        "max_age_ms": "2700"}
section, lines = "", []
for line in open("config/tiny.toml").read().splitlines():
    m = re.match(r"^\[([^\]]+)\]", line)
    if m:
        section = m.group(1)
    k = re.match(r"^(\w+) = ", line)
    if k and k.group(1) in edits.get(section, {}):
        line = f"{k.group(1)} = {edits[section][k.group(1)]}"
    lines.append(line)
    if line == "[runtime]":
        lines += [f'service_prefix = "t-{tag}"', f'iceoryx2_prefix = "iox2_{tag}_"']
lines += ["", "[runtime.processes]", f'runner = ["qemu-aarch64", "-L", "{sysroot}"]']
open(out, "w").write("\n".join(lines) + "\n")
PY
echo "== tiny pipeline under qemu-aarch64 ($(qemu-aarch64 --version | head -1))"
QEMU_LD_PREFIX=$SYSROOT timeout 900 qemu-aarch64 -L "$SYSROOT" "$BIN/aligndrive" run \
    --config "$work/qemu.toml" --frames 2 | tee "$work/out.txt"
grep -q "the sensor finished its frames" "$work/out.txt"
for s in sensor perception drive_path longitudinal control vehicle; do
    grep -q "^$s " "$work/out.txt" || { echo "no summary row for $s" >&2; exit 1; }
done
echo "== aarch64 pipeline: all six processes ran, frames through, clean stop"

if [ "${1:-}" = "--parity" ]; then
    echo "== tiny parity fixtures under qemu-aarch64"
    cargo test --release --target $T -p aligndrive-model --test perception_parity \
        --test drive_path_parity --test longitudinal_parity --test selection_control_parity
fi
