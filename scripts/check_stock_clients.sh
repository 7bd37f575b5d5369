#!/usr/bin/env bash
# Check that stock MAVLink clients work against the simulator:
#   1. MAVSDK-Python connects to vehicle 1 (system 2), arms, starts offboard and flies a velocity;
#   2. MAVProxy attaches headless to vehicle 0 (system 1) and sees it (heartbeat, mode, position).
# Needs the `tools` extra:  .venv/bin/pip install -e '.[tools]'
# Usage: scripts/check_stock_clients.sh [BASE_PORT]      (default 14540; vehicle i on BASE_PORT+i)
# Exit code 0 when both checks pass.
set -u
cd "$(dirname "$0")/.."
PY=${PY:-$PWD/.venv/bin/python}
BASE=${1:-14540}
MAVSDK_GRPC_PORT=${MAVSDK_GRPC_PORT:-50071}
WORK=$(mktemp -d)
trap 'kill "$SIM_PID" 2>/dev/null; wait "$SIM_PID" 2>/dev/null; rm -rf "$WORK"' EXIT

"$PY" -m sim_bridge.cli run --scenario empty -n 2 --no-zenoh --base-port "$BASE" \
  --log-level WARNING >"$WORK/sim.log" 2>&1 &
SIM_PID=$!

status=0
echo "== MAVSDK-Python on udpin://0.0.0.0:$((BASE + 1)) =="
if ! timeout 90 "$PY" - "$((BASE + 1))" "$MAVSDK_GRPC_PORT" <<'PYEOF'
import asyncio
import sys

from mavsdk import System
from mavsdk.offboard import VelocityNedYaw

port, grpc_port = int(sys.argv[1]), int(sys.argv[2])


async def first(gen, cond=lambda x: True):
    async for item in gen:
        if cond(item):
            return item


async def main() -> int:
    drone = System(port=grpc_port)
    await drone.connect(system_address=f"udpin://0.0.0.0:{port}")
    await asyncio.wait_for(first(drone.core.connection_state(), lambda s: s.is_connected), 20)
    print("connected")
    start = await asyncio.wait_for(first(drone.telemetry.position_velocity_ned()), 10)
    await drone.action.arm()
    print("armed")
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.start()
    print("offboard started")
    await drone.offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
    await asyncio.sleep(3.0)  # the flight itself: 3 s at 1 m/s north
    pv = await asyncio.wait_for(first(drone.telemetry.position_velocity_ned()), 5)
    moved = pv.position.north_m - start.position.north_m
    print(f"moved north {moved:.2f} m, velocity north {pv.velocity.north_m_s:.2f} m/s")
    mode = await asyncio.wait_for(first(drone.telemetry.flight_mode()), 5)
    print(f"flight mode {mode}")
    await drone.offboard.stop()
    await drone.action.disarm()
    print("offboard stopped, disarmed")
    return 0 if 2.4 < moved < 3.4 else 1


sys.exit(asyncio.run(main()))
PYEOF
then
  echo "MAVSDK check FAILED"; status=1
else
  echo "MAVSDK check passed"
fi

echo "== MAVProxy headless on udpin:127.0.0.1:$BASE =="
MAVPROXY=$(dirname "$PY")/mavproxy.py
(cd "$WORK" && exec "$PY" "$MAVPROXY" --master="udpin:127.0.0.1:$BASE" --daemon \
   --logfile="$WORK/mavproxy.tlog" >"$WORK/mavproxy.out" 2>&1) &
MP_PID=$!
for _ in $(seq 1 60); do  # up to 15 s for the vehicle to be detected and its mode shown
  grep -q "Detected vehicle 1:1" "$WORK/mavproxy.out" 2>/dev/null && grep -q "POSCTL" "$WORK/mavproxy.out" && break
  sleep 0.25
done
kill "$MP_PID" 2>/dev/null; wait "$MP_PID" 2>/dev/null
grep -E "Detected vehicle|POSCTL|online" "$WORK/mavproxy.out" | sort -u | head -5
if grep -q "Detected vehicle 1:1" "$WORK/mavproxy.out"; then
  echo "MAVProxy check passed"
else
  echo "MAVProxy check FAILED"; tail -20 "$WORK/mavproxy.out"; status=1
fi
exit $status
