//! dfinfer's MAVLink link against third-party implementations on loopback: pymavlink, playing
//! a PX4 or ArduPilot autopilot (`tests/peers/autopilot.py`), and MAVSDK, whose ActionServer
//! and MavlinkDirectServer play the autopilot (`tests/peers/mavsdk_autopilot.py`). pymavlink decodes what
//! dfinfer sends; the peer reports every heartbeat, setpoint and command it saw, and its own
//! verdicts, which the tests print and check. Expected values are worked by hand from the
//! commands (a slide of 0.25 m to the left from heading 0 is 0.25 m west, and so on) and from
//! the MAVLink common message set (MAV_FRAME_LOCAL_NED = 1, MAV_TYPE_ONBOARD_CONTROLLER = 18,
//! MAV_AUTOPILOT_INVALID = 8, MAV_CMD_NAV_LAND = 21, MAV_CMD_DO_SET_MODE = 176,
//! MAV_CMD_COMPONENT_ARM_DISARM = 400, MAV_CMD_NAV_TAKEOFF = 22).

mod common;

use deepfly_infer::fly::{Command, LinkError, VehicleLink};
use deepfly_infer::mav::{Firmware, MavlinkConfig, MavlinkLink};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

struct Peer {
    child: Child,
    report: PathBuf,
    _dir: tempfile::TempDir,
    port: u16,
    // Last field, dropped last: the next test's peer starts once this one is killed.
    _serial: std::sync::MutexGuard<'static, ()>,
}

/// Starts the pymavlink peer, or None (with a notice) where pymavlink is missing outside CI.
fn peer(extra: &[&str]) -> Option<Peer> {
    start_peer("pymavlink", "autopilot.py", extra)
}

fn start_peer(module: &str, script: &str, extra: &[&str]) -> Option<Peer> {
    let serial = common::serial();
    let import = format!("import {module}");
    if !common::have("python3", &["-c", &import], &format!("Python's {module}")) {
        return None;
    }
    let port = common::free_udp_port();
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("report.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/peers")
        .join(script);
    let child = std::process::Command::new("python3")
        .arg(script)
        .args(["--port", &port.to_string(), "--report"])
        .arg(&report)
        .args(["--duration", "40"])
        .args(extra)
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    Some(Peer {
        child,
        report,
        _dir: dir,
        port,
        _serial: serial,
    })
}

impl Peer {
    /// The link address that reaches it.
    fn address(&self) -> String {
        format!("udpout:127.0.0.1:{}", self.port)
    }

    /// Waits (bounded) for the peer to write its report after the landing.
    fn report(mut self) -> Value {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20) {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "the peer failed: {status}");
                let v: Value =
                    serde_json::from_slice(&std::fs::read(&self.report).unwrap()).unwrap();
                for line in v["verdicts"].as_array().unwrap() {
                    println!("peer: {}", line.as_str().unwrap());
                }
                return v;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        panic!("the peer did not finish");
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn cfg() -> MavlinkConfig {
    MavlinkConfig {
        connect_timeout_s: 10.0,
        ..MavlinkConfig::default()
    }
}

/// A leg straight ahead.
fn straight(forward_m: f64) -> Command {
    Command::Leg {
        forward_m,
        right_m: 0.0,
        up_m: 0.0,
        yaw_deg: 0.0,
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Arm, take-off, slide, leg, land against the peer as `firmware`; returns the report.
fn scripted_flight(firmware: &str) -> Option<Value> {
    let peer = peer(&["--firmware", firmware])?;
    let mut link = MavlinkLink::connect(&peer.address(), cfg()).expect("connects, arms, climbs");
    assert_eq!(
        link.firmware(),
        if firmware == "px4" {
            Firmware::Px4
        } else {
            Firmware::Ardupilot
        }
    );
    let start = link.odometry().expect("odometry");
    // Climbed to 1.5 m (arrival within 0.1 m).
    assert!(close(start.position_m[2], 1.5, 0.1), "{start:?}");
    link.execute(&Command::Slide { right_m: -0.25 }).unwrap();
    let slid = link.odometry().unwrap();
    // Heading 0 (north): the left is west, -x in the loop's east-north-up frame.
    assert!(
        close(slid.position_m[0] - start.position_m[0], -0.25, 0.1),
        "{slid:?}"
    );
    // A leg towards a waypoint 30° right: forward 4.33, right 2.5, turn 30°.
    link.execute(&Command::Leg {
        forward_m: 4.33,
        right_m: 2.5,
        up_m: 0.0,
        yaw_deg: 30.0,
    })
    .unwrap();
    let leg = link.odometry().unwrap();
    assert!(
        close(leg.position_m[1] - slid.position_m[1], 4.33, 0.1),
        "{leg:?}"
    );
    assert!(
        close(leg.position_m[0] - slid.position_m[0], 2.5, 0.1),
        "{leg:?}"
    );
    assert!(close(leg.yaw_deg, 30.0, 5.0), "{leg:?}");
    link.execute(&Command::Hover).unwrap();
    link.execute(&Command::Land).unwrap();
    let events = link.events();
    assert!(events.iter().any(|e| e.contains("landing")), "{events:?}");
    // Keep heartbeats going while the peer finishes its landing.
    let report = peer.report();
    drop(link);
    Some(report)
}

fn check_stream(r: &Value) {
    assert_eq!(r["heartbeat_fields_ok"], true, "{}", r["verdicts"]);
    let hb: Vec<&Value> = r["heartbeats"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|h| h["src"][1] == 191)
        .collect();
    assert!(hb.len() >= 3, "{} heartbeats", hb.len());
    for h in &hb {
        assert_eq!(h["type"], 18);
        assert_eq!(h["autopilot"], 8);
        assert_eq!(h["mavlink_version"], 3);
        assert_eq!(h["src"][0], 1);
    }
    let sps = r["setpoints"].as_array().unwrap();
    assert!(sps.len() > 20);
    for s in sps {
        assert_eq!(s["frame"], 1, "{s}");
        assert_eq!(s["type_mask"], 2552, "{s}");
        assert_eq!(s["target_system"], 1);
        assert_eq!(s["target_component"], 1);
        assert_eq!(s["vx"], 0.0);
        assert_eq!(s["yaw_rate"], 0.0);
    }
    assert!(
        r["setpoint_rate_hz"].as_f64().unwrap() > 2.0,
        "{}",
        r["verdicts"]
    );
    // Streamed throughout: never a gap that would end Offboard (PX4: 0.5 s).
    assert!(
        r["setpoint_max_gap_s"].as_f64().unwrap() < 0.5,
        "{}",
        r["verdicts"]
    );
    let verdicts = r["verdicts"].to_string();
    assert!(!verdicts.contains("left Offboard"), "{verdicts}");
    assert!(!verdicts.contains("refused"), "{verdicts}");
}

/// The setpoints of the leg: the last distinct target before landing, in local NED.
fn leg_target(r: &Value) -> (f64, f64, f64, f64) {
    let sps = r["setpoints"].as_array().unwrap();
    let land = r["land_command_at"].as_f64().unwrap();
    let far = sps
        .iter()
        .filter(|s| s["t"].as_f64().unwrap() < land)
        .max_by(|a, b| {
            a["x"]
                .as_f64()
                .unwrap()
                .total_cmp(&b["x"].as_f64().unwrap())
        })
        .unwrap();
    let g = |k: &str| far[k].as_f64().unwrap();
    (g("x"), g("y"), g("z"), g("yaw"))
}

/// The COMMAND_LONGs the peer got, in order, without SET_MESSAGE_INTERVAL (511).
fn commands(r: &Value) -> Vec<i64> {
    r["commands"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["command"].as_i64().unwrap())
        .filter(|&c| c != 511)
        .collect()
}

#[test]
fn px4_offboard_flight_seen_by_pymavlink() {
    let Some(r) = scripted_flight("px4") else {
        return;
    };
    check_stream(&r);
    let cmds = commands(&r);
    // PX4: Offboard (after the stream started), arm, then AUTO.LAND; no NAV_TAKEOFF.
    assert_eq!(cmds, [176, 400, 176], "{}", r["commands"]);
    let land = r["commands"].as_array().unwrap().last().unwrap();
    assert_eq!(
        (land["p2"].as_f64(), land["p3"].as_f64()),
        (Some(4.0), Some(6.0))
    );
    let set_mode = &r["commands"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["command"] == 176)
        .unwrap();
    assert_eq!(set_mode["p1"], 1.0); // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert_eq!(set_mode["p2"], 6.0); // PX4 main mode Offboard
    let first_sp = r["setpoints"][0]["t"].as_f64().unwrap();
    assert!(
        first_sp < set_mode["t"].as_f64().unwrap() - 0.5,
        "stream before Offboard"
    );
    // The leg's target, by hand: from (0 N, -0.25 E, -1.5 D) at heading 0, forward 4.33 m
    // (north) and 2.5 m right (east), heading 30°.
    let (n, e, d, yaw) = leg_target(&r);
    assert!(
        close(n, 4.33, 0.1) && close(e, 2.25, 0.1) && close(d, -1.5, 0.1),
        "{n} {e} {d}"
    );
    assert!(close(yaw.to_degrees(), 30.0, 0.5), "{yaw}");
    assert!(r["landed_at"].as_f64().is_some(), "the peer landed");
}

#[test]
fn ardupilot_guided_flight_seen_by_pymavlink() {
    let Some(r) = scripted_flight("ardupilot") else {
        return;
    };
    check_stream(&r);
    let cmds = commands(&r);
    // ArduPilot: GUIDED, arm, NAV_TAKEOFF to 1.5 m, then mode LAND (9).
    assert_eq!(cmds, [176, 400, 22, 176], "{}", r["commands"]);
    let land = r["commands"].as_array().unwrap().last().unwrap();
    assert_eq!(land["p2"], 9.0);
    let cs = r["commands"].as_array().unwrap();
    assert_eq!(cs.iter().find(|c| c["command"] == 176).unwrap()["p2"], 4.0); // GUIDED
    assert_eq!(cs.iter().find(|c| c["command"] == 22).unwrap()["p7"], 1.5);
    assert!(r["landed_at"].as_f64().is_some(), "the peer landed");
}

/// A 10 m leg north that the peer interrupts (`peer_args`), then what the loop does after a
/// lost link (fly.rs's end of flight): hover (refused: the link is lost, but the hold target is
/// streamed at once), then land (still sent, and acknowledged). Checks, from the peer's side,
/// that the land came within `within_s` of `quiet_key`'s time, that the last setpoint before it
/// was the hold — after the loss, where the vehicle was last seen (under 1.5 m/s × 3 s from
/// the start), not the leg's end at 10 m — and that the vehicle landed (there, when its
/// telemetry still came: `landed_at_hold`). Returns the link's error.
fn interrupted_leg(
    peer_args: &[&str],
    cfg: MavlinkConfig,
    quiet_key: &str,
    within_s: f64,
    landed_at_hold: bool,
) -> Option<LinkError> {
    let peer = peer(peer_args)?;
    let mut link = MavlinkLink::connect(&peer.address(), cfg).expect("connects");
    let t = Instant::now();
    let e = link.execute(&straight(10.0)).unwrap_err();
    assert!(matches!(e, LinkError::Lost(_)), "{e}");
    assert!(link.execute(&Command::Hover).is_err());
    link.execute(&Command::Land).unwrap();
    assert!(t.elapsed() < Duration::from_secs(10));
    let r = peer.report();
    let quiet = r[quiet_key].as_f64().expect("the peer went quiet");
    let land = r["land_command_at"].as_f64().unwrap();
    assert!(
        land - quiet < within_s,
        "quiet at {quiet} s, land at {land} s"
    );
    let last = r["setpoints"]
        .as_array()
        .unwrap()
        .iter()
        .rfind(|s| s["t"].as_f64().unwrap() < land)
        .unwrap();
    assert!(last["t"].as_f64().unwrap() > quiet, "{last}");
    let x = last["x"].as_f64().unwrap();
    assert!(x < 5.0, "held at {x} m north, the leg ended at 10 m");
    let at = r["final_position"][0].as_f64().unwrap();
    assert!(
        !landed_at_hold || (at - x).abs() < 0.5,
        "landed at {at} m north, held at {x}"
    );
    assert!(r["landed_at"].as_f64().is_some(), "the peer landed");
    let events = link.events();
    assert!(events.iter().any(|e| e.contains("link lost")), "{events:?}");
    Some(e)
}

#[test]
fn lost_heartbeat_mid_leg_holds_then_lands() {
    let cfg = MavlinkConfig {
        heartbeat_timeout_s: 1.5,
        ..cfg()
    };
    // Land within the heartbeat timeout plus a second of the silence.
    if let Some(e) = interrupted_leg(
        &["--silence-after-leg", "0.5"],
        cfg,
        "silence_at",
        2.5,
        true,
    ) {
        assert!(e.to_string().contains("heartbeat"), "{e}");
    }
}

#[test]
fn lost_telemetry_mid_leg_holds_then_lands() {
    // Land within the 1 s telemetry timeout plus a second. The hold is where the vehicle
    // was last seen, and it goes on moving unseen until the hold reaches it: it lands on the
    // way back.
    let args = ["--silence-telemetry-after-leg", "0.5"];
    if let Some(e) = interrupted_leg(&args, cfg(), "telemetry_silence_at", 2.0, false) {
        assert!(e.to_string().contains("no position telemetry"), "{e}");
    }
}

#[test]
fn mavsdk_action_server_accepts_arm_offboard_and_the_leg() {
    let Some(peer) = start_peer("mavsdk", "mavsdk_autopilot.py", &[]) else {
        return;
    };
    let cfg = MavlinkConfig {
        // MAVSDK's autopilot component follows PX4's modes.
        firmware: Firmware::Px4,
        ..cfg()
    };
    let mut link = MavlinkLink::connect(&peer.address(), cfg).expect("connects");
    link.execute(&Command::Slide { right_m: -0.25 }).unwrap();
    link.execute(&Command::Leg {
        forward_m: 4.33,
        right_m: 2.5,
        up_m: 0.0,
        yaw_deg: 30.0,
    })
    .unwrap();
    link.execute(&Command::Land).unwrap();
    let r = peer.report();
    drop(link);
    // MAVSDK discovered dfinfer and decoded its heartbeat (libmav's field names).
    let hb: Vec<&Value> = r["heartbeats"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|h| h["src"] == serde_json::json!([1, 191]))
        .collect();
    assert!(hb.len() >= 3, "{}", r["verdicts"]);
    for h in &hb {
        assert_eq!(
            (h["type"].as_i64(), h["autopilot"].as_i64()),
            (Some(18), Some(8)),
            "{h}"
        );
        assert_eq!(h["mavlink_version"], 3);
    }
    // ActionServer: the arm request and Offboard accepted (result 1 = SUCCESS), then LAND.
    assert_eq!(r["arms"][0]["arm"], true, "{}", r["arms"]);
    assert_eq!(r["arms"][0]["result"], "1");
    let modes: Vec<&str> = r["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    assert_eq!(modes, ["OFFBOARD", "LAND"], "{}", r["modes"]);
    // The setpoints as MAVSDK decoded them: > 2 Hz, frame and mask, and the leg's values.
    assert!(r["setpoint_rate_hz"].as_f64().unwrap() > 2.0);
    assert!(r["setpoint_max_gap_s"].as_f64().unwrap() < 0.5);
    let sps = r["setpoints"].as_array().unwrap();
    for sp in sps {
        assert_eq!(sp["coordinate_frame"], 1, "{sp}");
        assert_eq!(sp["type_mask"], 2552, "{sp}");
        assert_eq!(
            (
                sp["target_system"].as_i64(),
                sp["target_component"].as_i64()
            ),
            (Some(1), Some(1))
        );
    }
    // By hand: climb to 1.5 m, 0.25 m west, then 4.33 m north and 2.5 m east, heading 30°.
    let leg = sps.last().unwrap();
    let g = |k: &str| leg[k].as_f64().unwrap();
    assert!(
        close(g("x"), 4.33, 0.1) && close(g("y"), 2.25, 0.1),
        "{leg}"
    );
    assert!(
        close(g("z"), -1.5, 0.1) && close(g("yaw").to_degrees(), 30.0, 0.5),
        "{leg}"
    );
    assert!(r["landed_at"].as_f64().is_some(), "{}", r["verdicts"]);
}

#[test]
fn a_refused_arm_request_is_an_error_naming_the_command() {
    let Some(peer) = peer(&["--deny-arm", "--duration", "8"]) else {
        return;
    };
    let e = MavlinkLink::connect(&peer.address(), cfg())
        .err()
        .expect("refused");
    assert!(matches!(e, LinkError::Refused(_)), "{e}");
    let text = e.to_string();
    assert!(
        text.contains("MAV_CMD_COMPONENT_ARM_DISARM") && text.contains("DENIED"),
        "{text}"
    );
}

#[test]
fn an_unanswered_arm_request_is_sent_again() {
    let Some(peer) = peer(&["--ignore-first-arm"]) else {
        return;
    };
    let mut link =
        MavlinkLink::connect(&peer.address(), cfg()).expect("the second try is answered");
    link.execute(&Command::Land).unwrap();
    let r = peer.report();
    let arms: Vec<&Value> = r["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["command"] == 400)
        .collect();
    // Two tries, confirmation 0 then 1, a second apart (ack_timeout_s).
    assert_eq!(arms.len(), 2, "{}", r["commands"]);
    assert_eq!(
        (
            arms[0]["confirmation"].as_i64(),
            arms[1]["confirmation"].as_i64()
        ),
        (Some(0), Some(1))
    );
    let gap = arms[1]["t"].as_f64().unwrap() - arms[0]["t"].as_f64().unwrap();
    assert!((0.9..1.5).contains(&gap), "{gap}");
    assert!(
        link.events()
            .iter()
            .any(|e| e.contains("no answer (try 1 of 3)"))
    );
}

#[test]
fn a_leg_that_does_not_arrive_fails_and_holds() {
    let Some(peer) = peer(&["--stuck-on-leg"]) else {
        return;
    };
    // A 5 m leg may take 3.2 s + 5 m / 10 m/s = 3.7 s here (the 1.5 m climb 3.35 s: enough).
    let cfg = MavlinkConfig {
        move_margin_s: 3.2,
        min_speed_mps: 10.0,
        ..cfg()
    };
    let mut link = MavlinkLink::connect(&peer.address(), cfg).expect("connects");
    let t = Instant::now();
    let e = link.execute(&straight(5.0)).unwrap_err();
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    assert!(matches!(e, LinkError::Refused(_)), "{e}");
    assert!(e.to_string().contains("not there after 4 s: 5.00 m"), "{e}");
    link.execute(&Command::Land).unwrap();
    let r = peer.report();
    // The last target before landing is where the vehicle is (the hold), not 5 m on.
    let land = r["land_command_at"].as_f64().unwrap();
    let last = r["setpoints"]
        .as_array()
        .unwrap()
        .iter()
        .rfind(|s| s["t"].as_f64().unwrap() < land)
        .unwrap();
    assert!(last["x"].as_f64().unwrap().abs() < 0.1, "{last}");
}
