#!/usr/bin/env python3
"""MAVSDK (PyPI `mavsdk`) playing the autopilot on loopback, for dfinfer's MAVLink link tests.

MAVSDK's own server plugins answer dfinfer: ActionServer accepts the arm request and the
mode change (MAVSDK maps DO_SET_MODE onto PX4's flight modes) and the land command;
MavlinkDirectServer decodes every heartbeat and SET_POSITION_TARGET_LOCAL_NED that dfinfer
sends, with MAVSDK's MAVLink library (libmav). A point mass flies to the streamed target, and
its LOCAL_POSITION_NED / ATTITUDE go back out through MavlinkDirectServer. At the end the peer
writes what MAVSDK saw, and its own verdicts, as JSON.

    mavsdk_autopilot.py --port P --report FILE [--duration S]
"""

import argparse
import json
import os
import threading
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action_server.action_server import (
    ActionServer,
    AllowableFlightModes,
    FlightMode,
)
from mavsdk.plugins.mavlink_direct_server.mavlink_direct_server import (
    MavlinkDirectServer,
    MavlinkMessage,
)
from pointmass import PointMass

ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, required=True)
ap.add_argument("--report", required=True)
ap.add_argument("--duration", type=float, default=40.0)
args = ap.parse_args()

cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
mavsdk = Mavsdk(cfg)
result = mavsdk.add_any_connection(f"udpin://127.0.0.1:{args.port}")
server = mavsdk.server_component()
action = ActionServer(server)
direct = MavlinkDirectServer(server)

t0 = time.monotonic()
now = lambda: time.monotonic() - t0  # noqa: E731
lock = threading.Lock()
state = dict(armed=False, mode=None, landing=False, landed_at=None, target=None)
body = PointMass()
pos, vel, yaw = body.pos, body.vel, body.yaw
heartbeats, setpoints, arms, modes, lands = [], [], [], [], []
verdicts = [f"connection: {result}"]

action.set_armable(True, True)
action.set_disarmable(True, True)
action.set_allow_takeoff(True)
action.set_allowable_flight_modes(
    AllowableFlightModes(can_auto_mode=True, can_guided_mode=True, can_stabilize_mode=True,
                         can_auto_rtl_mode=True, can_auto_takeoff_mode=True,
                         can_auto_land_mode=True, can_auto_loiter_mode=True)
)


def on_arm(res, arm, _):
    with lock:
        arms.append(dict(t=now(), result=str(res), arm=bool(arm.arm)))
        if arm.arm:
            state["armed"] = True


def on_mode(res, mode, _):
    with lock:
        modes.append(dict(t=now(), result=str(res), mode=FlightMode(mode).name))
        state["mode"] = FlightMode(mode).name
        if FlightMode(mode) == FlightMode.LAND:
            state["landing"] = True


def on_land(res, _data, _):
    with lock:
        lands.append(dict(t=now(), result=str(res)))
        state["landing"] = True


def on_heartbeat(msg, _):
    f = json.loads(msg.fields_json)
    with lock:
        heartbeats.append(dict(t=now(), src=[msg.system_id, msg.component_id], **f))


def on_setpoint(msg, _):
    f = json.loads(msg.fields_json)
    with lock:
        setpoints.append(dict(t=now(), src=[msg.system_id, msg.component_id], **f))
        state["target"] = (f["x"], f["y"], f["z"], f["yaw"])


action.subscribe_arm_disarm(on_arm)
action.subscribe_flight_mode_change(on_mode)
action.subscribe_land(on_land)
direct.subscribe_message("HEARTBEAT", on_heartbeat)
direct.subscribe_message("SET_POSITION_TARGET_LOCAL_NED", on_setpoint)


def send(name, **fields):
    direct.send_message(
        MavlinkMessage(message_name=name, system_id=1, component_id=1,
                       fields_json=json.dumps(fields))
    )


last_tel = -1.0
while now() < args.duration:
    dt = 0.02
    with lock:
        armed, landing, target = state["armed"], state["landing"], state["target"]
        flying = state["mode"] == "OFFBOARD"
    if landing and armed:
        if body.descend(dt):
            with lock:
                state["armed"], state["landing"], state["landed_at"] = False, False, now()
                action.set_armed_state(False)
    elif armed and flying and target is not None:
        body.fly_to(target, dt)
    else:
        body.hold()
    pos, vel, yaw = body.pos, body.vel, body.yaw
    t = now()
    if t - last_tel >= 0.05:
        ms = int(t * 1000)
        send("LOCAL_POSITION_NED", time_boot_ms=ms, x=pos[0], y=pos[1], z=pos[2],
             vx=vel[0], vy=vel[1], vz=vel[2])
        send("ATTITUDE", time_boot_ms=ms, roll=0.0, pitch=0.0, yaw=yaw, rollspeed=0.0,
             pitchspeed=0.0, yawspeed=0.0)
        last_tel = t
    with lock:
        landed_at = state["landed_at"]
    if landed_at is not None and t - landed_at > 0.5:
        break
    time.sleep(dt)

with lock:
    ours = [h for h in heartbeats if h["src"] == [1, 191]]
    verdicts.append(f"MAVSDK saw {len(ours)} heartbeats from 1/191: "
                    + (json.dumps({k: v for k, v in ours[0].items() if k not in ('t',)}) if ours else "none"))
    verdicts.append(f"arm requests: {arms}")
    verdicts.append(f"mode changes: {modes}")
    verdicts.append(f"land requests: {lands}")
    stream = [s["t"] for s in setpoints]
    rate = (len(stream) - 1) / (stream[-1] - stream[0]) if len(stream) > 1 else 0.0
    gap = max((b - a for a, b in zip(stream, stream[1:])), default=None)
    verdicts.append(f"{len(setpoints)} setpoints at {rate:.1f} Hz, longest gap {gap} s")
    report = dict(heartbeats=heartbeats, setpoints=setpoints, arms=arms, modes=modes,
                  lands=lands, verdicts=verdicts, setpoint_rate_hz=rate, setpoint_max_gap_s=gap,
                  landed_at=state["landed_at"], final_position=pos)
tmp = args.report + ".tmp"
with open(tmp, "w") as f:
    json.dump(report, f)
os.replace(tmp, args.report)
os._exit(0)  # MAVSDK's threads would keep the interpreter alive
