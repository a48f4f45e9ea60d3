#!/usr/bin/env python3
"""A scripted autopilot on loopback, built on pymavlink, for dfinfer's MAVLink link tests.

It plays PX4 (Offboard) or ArduPilot (GUIDED): sends its heartbeat at 1 Hz and
LOCAL_POSITION_NED / ATTITUDE at 20 Hz, acknowledges commands the way the firmware does
(PX4 refuses Offboard unless setpoints are already streaming at over 2 Hz), and flies a
point-mass towards the streamed position target (1.5 m/s, 120 deg/s). pymavlink decodes every
message dfinfer sends; at the end the peer writes what it saw and its own verdicts as JSON.

    autopilot.py --port P --report FILE [--firmware px4|ardupilot] [--silence-after-leg S]

--silence-after-leg S: S seconds after a target more than 1 m away appears (a leg), stop
sending heartbeats (telemetry goes on), to test dfinfer's failsafe;
--silence-telemetry-after-leg S: the same for LOCAL_POSITION_NED and ATTITUDE (heartbeats go
on); --deny-arm: refuse the arm request (MAV_RESULT_DENIED); --ignore-first-arm: leave the
first arm request unanswered (a lost message), answer the next; --stuck-on-leg: from the first
leg on, the vehicle no longer moves (a controller that ignores the targets, a snagged drone).
"""

import argparse
import json
import math
import os
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pointmass import PointMass  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, required=True)
ap.add_argument("--report", required=True)
ap.add_argument("--firmware", default="px4", choices=["px4", "ardupilot"])
ap.add_argument("--silence-after-leg", type=float, default=None)
ap.add_argument("--silence-telemetry-after-leg", type=float, default=None)
ap.add_argument("--deny-arm", action="store_true")
ap.add_argument("--ignore-first-arm", action="store_true")
ap.add_argument("--stuck-on-leg", action="store_true")
ap.add_argument("--duration", type=float, default=60.0)
args = ap.parse_args()

m = mavutil.mavlink_connection(
    f"udpin:127.0.0.1:{args.port}", source_system=1, source_component=1, dialect="common"
)
mav = mavutil.mavlink
PX4 = args.firmware == "px4"
PX4_OFFBOARD = 6 << 16  # custom_mode: main mode in bits 16..23
COPTER_GUIDED = 4

t0 = time.monotonic()
now = lambda: time.monotonic() - t0  # noqa: E731
body = PointMass()
pos, vel, yaw = body.pos, body.vel, body.yaw
armed = False
mode = 0
target = None  # (n, e, d, yaw)
landing = False
landed_at = None
takeoff_alt = None
heartbeats, setpoints, commands = [], [], []
verdicts = []
silence_at = None
ignored_arm = False
tel_silence_at = None
leg_seen_at = None
last_hb = last_tel = -1.0


def ack(cmd, result):
    m.mav.command_ack_send(cmd, result)


def in_control():
    return mode == (PX4_OFFBOARD if PX4 else COPTER_GUIDED)


while now() < args.duration:
    # Everything that has arrived.
    while True:
        msg = m.recv_match(blocking=False)
        if msg is None:
            break
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            heartbeats.append(
                dict(
                    t=now(), src=src, type=msg.type, autopilot=msg.autopilot,
                    base_mode=msg.base_mode, custom_mode=msg.custom_mode,
                    system_status=msg.system_status, mavlink_version=msg.mavlink_version,
                    v2=msg.get_msgbuf()[0] == 0xFD,
                )
            )
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            sp = dict(
                t=now(), src=src, target_system=msg.target_system,
                target_component=msg.target_component, frame=msg.coordinate_frame,
                type_mask=msg.type_mask, x=msg.x, y=msg.y, z=msg.z, yaw=msg.yaw,
                vx=msg.vx, afx=msg.afx, yaw_rate=msg.yaw_rate, in_control=in_control(),
            )
            setpoints.append(sp)
            if in_control() or PX4:
                target = (msg.x, msg.y, msg.z, msg.yaw)
            # A leg: a target over 1 m away across (the climb is straight up).
            if leg_seen_at is None and armed and math.hypot(msg.x - pos[0], msg.y - pos[1]) > 1.0:
                leg_seen_at = now()
        elif kind == "COMMAND_LONG":
            c = msg.command
            commands.append(dict(t=now(), command=c, p1=msg.param1, p2=msg.param2,
                                 p3=msg.param3, p7=msg.param7, confirmation=msg.confirmation,
                                 target_system=msg.target_system,
                                 target_component=msg.target_component))
            if c == mav.MAV_CMD_DO_SET_MODE:
                want = int(msg.param2)
                if (PX4 and want == 4 and int(msg.param3) == 6) or (not PX4 and want == 9):
                    landing = True  # AUTO.LAND / LAND
                    mode = (want << 16 | int(msg.param3) << 24) if PX4 else want
                    ack(c, mav.MAV_RESULT_ACCEPTED)
                elif PX4:
                    recent = [s for s in setpoints if s["t"] > now() - 1.0]
                    if want == 6 and len(recent) < 3:
                        verdicts.append("PX4 refused Offboard: no setpoint stream yet")
                        ack(c, mav.MAV_RESULT_DENIED)
                    else:
                        mode = want << 16
                        ack(c, mav.MAV_RESULT_ACCEPTED)
                else:
                    mode = want
                    ack(c, mav.MAV_RESULT_ACCEPTED)
            elif c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                if args.deny_arm:
                    verdicts.append("arm request denied (as told)")
                    ack(c, mav.MAV_RESULT_DENIED)
                elif args.ignore_first_arm and not ignored_arm:
                    ignored_arm = True
                    verdicts.append("first arm request left unanswered (as told)")
                else:
                    armed = msg.param1 == 1.0
                    ack(c, mav.MAV_RESULT_ACCEPTED)
            elif c == mav.MAV_CMD_NAV_TAKEOFF:
                if PX4 or not (armed and in_control()):
                    ack(c, mav.MAV_RESULT_DENIED)
                else:
                    takeoff_alt = msg.param7
                    target = (pos[0], pos[1], -msg.param7, yaw)
                    ack(c, mav.MAV_RESULT_ACCEPTED)
            elif c == mav.MAV_CMD_NAV_LAND:
                landing = True
                ack(c, mav.MAV_RESULT_ACCEPTED)
            elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                ack(c, mav.MAV_RESULT_ACCEPTED)
            else:
                ack(c, mav.MAV_RESULT_UNSUPPORTED)

    t = now()
    if leg_seen_at is not None and args.silence_after_leg is not None and silence_at is None:
        if t - leg_seen_at >= args.silence_after_leg:
            silence_at = t
            verdicts.append(f"heartbeat stopped at {t:.2f} s, mid-leg")
    tel = args.silence_telemetry_after_leg
    if leg_seen_at is not None and tel is not None and tel_silence_at is None:
        if t - leg_seen_at >= tel:
            tel_silence_at = t
            verdicts.append(f"telemetry stopped at {t:.2f} s, mid-leg")

    # PX4's offboard loss: no setpoint for 0.5 s (COM_OF_LOSS_T) while in Offboard.
    if PX4 and in_control() and armed and not landing and setpoints:
        if t - setpoints[-1]["t"] > 0.5:
            verdicts.append(f"PX4 left Offboard at {t:.2f} s: setpoint stream stopped")
            mode = 0
            target = None

    dt = 0.02
    if landing and armed:
        if body.descend(dt):
            armed, landing, landed_at = False, False, t
    elif args.stuck_on_leg and leg_seen_at is not None:
        body.hold()
    elif armed and target is not None and (in_control() or takeoff_alt is not None):
        body.fly_to(target, dt)
    else:
        body.hold()
    pos, vel, yaw = body.pos, body.vel, body.yaw

    if silence_at is None and t - last_hb >= 1.0:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        m.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_PX4 if PX4 else mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base, mode, mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY,
        )
        last_hb = t
    if tel_silence_at is None and t - last_tel >= 0.05:
        ms = int(t * 1000)
        m.mav.local_position_ned_send(ms, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2])
        m.mav.attitude_send(ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        last_tel = t
    if landed_at is not None and t - landed_at > 0.5:
        break
    time.sleep(dt)

# The peer's own checks of what dfinfer sent.
ours = [h for h in heartbeats if h["src"][1] == 191]
hb_ok = bool(ours) and all(
    h["type"] == mav.MAV_TYPE_ONBOARD_CONTROLLER and h["autopilot"] == mav.MAV_AUTOPILOT_INVALID
    and h["mavlink_version"] == 3 and h["v2"] for h in ours
)
verdicts.append(f"{len(ours)} heartbeats from 1/191, fields {'ok' if hb_ok else 'WRONG'}")
if len(ours) >= 2:
    gaps = [b["t"] - a["t"] for a, b in zip(ours, ours[1:])]
    verdicts.append(f"heartbeat interval {min(gaps):.2f}-{max(gaps):.2f} s")
frames = sorted({s["frame"] for s in setpoints})
masks = sorted({s["type_mask"] for s in setpoints})
verdicts.append(f"{len(setpoints)} setpoints, frames {frames}, type masks {masks}")
def is_land(c):
    if c["command"] == mav.MAV_CMD_NAV_LAND:
        return True
    return c["command"] == mav.MAV_CMD_DO_SET_MODE and (
        (PX4 and int(c["p2"]) == 4 and int(c["p3"]) == 6) or (not PX4 and int(c["p2"]) == 9))


first_land = next((c["t"] for c in commands if is_land(c)), None)
stream = [s["t"] for s in setpoints if first_land is None or s["t"] <= first_land]
max_gap = max((b - a for a, b in zip(stream, stream[1:])), default=None)
rate = (len(stream) - 1) / (stream[-1] - stream[0]) if len(stream) > 1 else 0.0
verdicts.append(f"setpoint rate {rate:.1f} Hz, longest gap {max_gap} s until landing")
report = dict(
    firmware=args.firmware, heartbeats=heartbeats, setpoints=setpoints, commands=commands,
    verdicts=verdicts, heartbeat_fields_ok=hb_ok, setpoint_rate_hz=rate,
    setpoint_max_gap_s=max_gap, silence_at=silence_at, telemetry_silence_at=tel_silence_at, landed_at=landed_at,
    land_command_at=first_land, final_position=pos, final_yaw=yaw, mode=mode,
)
tmp = args.report + ".tmp"
with open(tmp, "w") as f:
    json.dump(report, f)
os.replace(tmp, args.report)
