#!/usr/bin/env bash
# Interoperability check: ur_rtde (SDU Robotics, PyPI `ur-rtde` 1.6.5), a client nobody
# here wrote, connects to the simulated UR5e's RTDE server, sets up its full default
# output recipe at 500 Hz, starts, and reads joint positions, TCP pose and modes that
# must match the simulator's own state. ur_rtde always uses port 30004, so the
# simulator serves 127.0.0.1:30004 (the port must be free).
#
#   deploy/check-ur-rtde.sh            # builds follower-site, makes .venv-ur-rtde once
set -euo pipefail
cd "$(dirname "$0")/.."

venv=${UR_RTDE_VENV:-.venv-ur-rtde}
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import rtde_receive" 2>/dev/null; then
  if ! python3 -m venv "$venv"; then
    # A machine without Python's venv module (Debian splits it out): install it.
    apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    rm -rf "$venv" && python3 -m venv "$venv"
  fi
  "$venv/bin/pip" install --quiet "ur-rtde==1.6.5"
fi
# The same build as the README's test command (same features, so nothing recompiles
# after `cargo test --workspace`); it builds every binary.
cargo test --workspace --no-run --quiet
sim_log=$(mktemp)
"${CARGO_TARGET_DIR:-target}/debug/follower-site" sim-ur5e --rtde 127.0.0.1:30004 --initial-joints=0.3,-1.2,1.5,-1.9,-1.57,0.4 >"$sim_log" &
sim=$!
trap 'kill $sim 2>/dev/null; wait $sim 2>/dev/null; rm -f "$sim_log"' EXIT
for _ in $(seq 100); do [ -s "$sim_log" ] && break; sleep 0.1; done
[ -s "$sim_log" ] || { echo "the simulator did not start"; exit 1; }

"$venv/bin/python" - "$(head -n1 "$sim_log")" <<'PY'
import json, sys, time
import rtde_receive

sim = json.loads(sys.argv[1])
receive = rtde_receive.RTDEReceiveInterface("127.0.0.1")
deadline = time.time() + 5
while time.time() < deadline and receive.getTimestamp() == 0.0:
    time.sleep(0.01)
q = receive.getActualQ()
tcp = receive.getActualTCPPose()
checks = {
    "connected": receive.isConnected(),
    "streaming (timestamp advances)": receive.getTimestamp() > 0.0,
    "actual_q matches the simulator": max(abs(a - b) for a, b in zip(q, sim["actual_q"])) < 1e-9,
    "actual_TCP_pose matches the simulator": max(abs(a - b) for a, b in zip(tcp, sim["actual_TCP_pose"])) < 1e-9,
    "robot mode running (7)": receive.getRobotMode() == 7,
    "safety mode normal (1)": receive.getSafetyMode() == 1,
}
receive.disconnect()
for name, ok in checks.items():
    print(("ok    " if ok else "FAIL  ") + name)
print("ur_rtde read q =", [round(x, 6) for x in q], "tcp =", [round(x, 6) for x in tcp])
sys.exit(0 if all(checks.values()) else 1)
PY
