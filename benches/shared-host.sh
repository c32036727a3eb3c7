#!/usr/bin/env bash
# The command stream on a shared host (README, "Real time on a shared
# host"): runs `autograsp run` on the paper-size random model for 8 s
# beside N busy-loop processes at normal priority, against a separate
# `autograsp sim-hand --log` (under `chrt -f 60` where allowed, standing in
# for the hand's own controller), and prints what the hand received (rate,
# largest and p99 gap between position commands) next to the loop's own
# summary, plus `bench`'s step time in the same run.
#
# usage: benches/shared-host.sh [BUSY_LOOPS (default 2)] [extra `run` options]
# needs: a release build (cargo build --release), python3
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release/autograsp
busy=${1:-2}
shift || true
work=$(mktemp -d)
trap '[ -n "${KEEP:-}" ] && cp "$work/hand.log" "$KEEP"; rm -rf "$work"' EXIT
"$bin" init --config paper --out "$work/paper.safetensors" >/dev/null
echo "== bench (same run)"
"$bin" bench --device cpu --checkpoint "$work/paper.safetensors" --steps 8 2>/dev/null | grep -E '^step'
pids=()
for _ in $(seq 1 "$busy"); do (while :; do :; done) & pids+=($!); done
rt=()
if chrt -f 60 true 2>/dev/null; then rt=(chrt -f 60); fi
"${rt[@]}" "$bin" sim-hand --object 60 --duration 60 --log "$work/hand.log" >"$work/sim.out" 2>/dev/null &
sim=$!
sleep 0.5
port=$(head -1 "$work/sim.out")
status=0
AUTOGRASP_LOG=warn "$bin" run --synthetic --device cpu --hand "$port" \
    --checkpoint "$work/paper.safetensors" --duration 8 "$@" >"$work/run.out" 2>"$work/run.err" || status=$?
sleep 0.3
kill "$sim" "${pids[@]}" 2>/dev/null || true
wait 2>/dev/null || true
echo "== beside $busy busy loops: run exited $status"
python3 - "$work/hand.log" <<'PY'
import sys
rows = [l.split() for l in open(sys.argv[1]) if l.strip()]
t = [int(r[0]) for r in rows]
is_open = [all(abs(float(v)) < 0.005 for v in r[1:]) for r in rows]
# The run ends with open commands: the stop's open (its first frame counts
# as the stream's last interval), the rest of its burst, then the run
# guard's repeat. The stream is measured up to that first open frame.
end = len(t)
while end > 0 and is_open[end - 1]:
    end -= 1
extra = ""
if 0 < end < len(t):
    stop_open = end
    tail = (t[-1] - t[stop_open]) / 1000
    extra = (f"; then {len(t) - stop_open - 1} more open frames (burst and guard), "
             f"the last {tail:.1f} ms after the stop's first")
    t = t[: stop_open + 1]
else:
    extra = "; (no periodic command differs from open: every gap counted)"
gaps = sorted((b - a) / 1000 for a, b in zip(t, t[1:]))
span = (t[-1] - t[0]) / 1e6
p99 = gaps[int(0.99 * (len(gaps) - 1))]
print(f"at the hand: {len(t)} commands in {span:.2f} s = {len(t) / span:.2f} Hz; "
      f"gap max {gaps[-1]:.1f} ms, p99 {p99:.1f} ms{extra}")
PY
grep -E 'commands:|inference:|latency|POLICY|scheduling' "$work/run.out"
grep -E 'watchdog|refused' "$work/run.err" || true
