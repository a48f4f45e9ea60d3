//! A MAVLink vehicle link for PX4 (Offboard) and ArduPilot (GUIDED), behind [`VehicleLink`].
//!
//! dfinfer acts as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, component 191): a
//! heartbeat at 1 Hz; arm and mode change by COMMAND_LONG with COMMAND_ACK handling, retries
//! and timeouts; and, from before the mode change to the landing, a SET_POSITION_TARGET_LOCAL_NED
//! stream at `setpoint_hz` (PX4 leaves Offboard when setpoints arrive at under 2 Hz).
//!
//! **Frame and type mask.** The loop's commands are body-frame offsets (forward, right, up) and
//! relative headings. Each is turned, once, into an absolute target in MAV_FRAME_LOCAL_NED from
//! the vehicle's position and heading when the command starts, and that target is streamed:
//! a body-offset frame (MAV_FRAME_BODY_OFFSET_NED) would be re-applied to wherever the vehicle
//! is on every message of the stream, so the target would run away. Type mask 0x9F8 (2552):
//! position and yaw used; velocity, acceleration and yaw rate ignored.
//!
//! **Telemetry.** LOCAL_POSITION_NED and ATTITUDE (requested at 20 Hz with
//! MAV_CMD_SET_MESSAGE_INTERVAL) give the odometry the loop checks the slide with, and tell
//! when a move has arrived and settled; a downward DISTANCE_SENSOR, when there is one, is the
//! height above what is below.
//!
//! **Failsafes.** No vehicle heartbeat for `heartbeat_timeout_s`, or no position for
//! `telemetry_timeout_s`, and the command in progress fails with [`LinkError::Lost`] after the
//! streamed target is set to the last known position (hold); a command the vehicle refuses, or
//! does not acknowledge after `command_attempts` tries, fails with [`LinkError::Refused`]. The
//! loop then hovers and lands (the land command is still sent). Landing is the firmware's land
//! mode (PX4 AUTO.LAND, ArduPilot LAND) by DO_SET_MODE, else MAV_CMD_NAV_LAND. Every
//! transition is logged.

use crate::fly::{Command, LinkError, Odometry, VehicleLink};
use mavlink::dialects::common::{
    ATTITUDE_DATA, COMMAND_LONG_DATA, DISTANCE_SENSOR_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavResult,
    MavSensorOrientation, MavState, MavType, PositionTargetTypemask,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavlink::{Connectable, ConnectionAddress, MavConnection, MavHeader};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Position and yaw used; velocity (0x38), acceleration (0x1C0) and yaw rate (0x800) ignored.
pub const TYPE_MASK: u16 = 0x9F8;
/// PX4's custom main mode "Offboard" (px4_custom_mode.h), in DO_SET_MODE's param2.
pub const PX4_MAIN_MODE_OFFBOARD: f32 = 6.0;
/// PX4's main mode AUTO and its sub-mode LAND (px4_custom_mode.h), DO_SET_MODE's param2, 3.
pub const PX4_MAIN_MODE_AUTO: f32 = 4.0;
pub const PX4_SUB_MODE_AUTO_LAND: f32 = 6.0;
/// ArduCopter's mode numbers for GUIDED and LAND, in DO_SET_MODE's param2.
pub const ARDUCOPTER_MODE_GUIDED: f32 = 4.0;
pub const ARDUCOPTER_MODE_LAND: f32 = 9.0;

/// Which autopilot is on the other end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Firmware {
    /// Read it from the vehicle's heartbeat (MAV_AUTOPILOT_PX4 or _ARDUPILOTMEGA).
    Auto,
    Px4,
    Ardupilot,
}

/// The MAVLink link's settings (`[mavlink]` in the fly config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// Our system id (a companion computer takes its autopilot's).
    pub system_id: u8,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// The autopilot: auto, px4 or ardupilot.
    pub firmware: Firmware,
    /// Rate of the setpoint stream, Hz (PX4 leaves Offboard under 2 Hz).
    pub setpoint_hz: f64,
    /// Seconds to wait for the vehicle's first heartbeat and position.
    pub connect_timeout_s: f64,
    /// Seconds without a vehicle heartbeat before the link counts as lost.
    pub heartbeat_timeout_s: f64,
    /// Seconds without position telemetry before the link counts as lost.
    pub telemetry_timeout_s: f64,
    /// Seconds to wait for a COMMAND_ACK before sending the command again.
    pub ack_timeout_s: f64,
    /// Times a command is sent before it counts as unacknowledged.
    pub command_attempts: u32,
    /// A move has arrived within this distance of its target, metres.
    pub arrival_m: f64,
    /// ... and within this of its heading, degrees.
    pub arrival_deg: f64,
    /// ... and settled below this speed, m/s.
    pub settle_mps: f64,
    /// A move fails if it takes longer than its length at this speed plus `move_margin_s`.
    pub min_speed_mps: f64,
    /// See `min_speed_mps`, seconds.
    pub move_margin_s: f64,
    /// Arm, take control (Offboard / GUIDED) and climb this high at the start, metres; 0: the
    /// vehicle is already flying and dfinfer only takes control.
    pub takeoff_m: f64,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 191,
            firmware: Firmware::Auto,
            setpoint_hz: 10.0,
            connect_timeout_s: 10.0,
            heartbeat_timeout_s: 3.0,
            telemetry_timeout_s: 1.0,
            ack_timeout_s: 1.0,
            command_attempts: 3,
            arrival_m: 0.1,
            arrival_deg: 5.0,
            settle_mps: 0.15,
            min_speed_mps: 0.3,
            move_margin_s: 10.0,
            takeoff_m: 1.5,
        }
    }
}

impl MavlinkConfig {
    /// Settings that cannot work, named.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("setpoint_hz", self.setpoint_hz),
            ("connect_timeout_s", self.connect_timeout_s),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s),
            ("telemetry_timeout_s", self.telemetry_timeout_s),
            ("ack_timeout_s", self.ack_timeout_s),
            ("arrival_m", self.arrival_m),
            ("arrival_deg", self.arrival_deg),
            ("settle_mps", self.settle_mps),
            ("min_speed_mps", self.min_speed_mps),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("mavlink.{name} must be a positive number, not {v}"));
            }
        }
        if self.setpoint_hz <= 2.0 {
            return Err(format!(
                "mavlink.setpoint_hz is {}: PX4 leaves Offboard at 2 Hz or less",
                self.setpoint_hz
            ));
        }
        if self.command_attempts == 0 {
            return Err("mavlink.command_attempts must be at least 1".into());
        }
        if !(self.takeoff_m.is_finite() && self.takeoff_m >= 0.0) {
            return Err(format!(
                "mavlink.takeoff_m must be ≥ 0, not {}",
                self.takeoff_m
            ));
        }
        if !(self.move_margin_s.is_finite() && self.move_margin_s >= 0.0) {
            return Err(format!(
                "mavlink.move_margin_s must be ≥ 0, not {}",
                self.move_margin_s
            ));
        }
        Ok(())
    }
}

/// A position and heading in the vehicle's local NED frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedTarget {
    pub north_m: f64,
    pub east_m: f64,
    pub down_m: f64,
    /// Heading, radians clockwise from north.
    pub yaw_rad: f64,
}

/// The local NED target of a body-frame offset (forward, right, up) from `at`, heading kept.
pub fn offset_target(at: &NedTarget, forward_m: f64, right_m: f64, up_m: f64) -> NedTarget {
    let (s, c) = at.yaw_rad.sin_cos();
    NedTarget {
        north_m: at.north_m + forward_m * c - right_m * s,
        east_m: at.east_m + forward_m * s + right_m * c,
        down_m: at.down_m - up_m,
        yaw_rad: at.yaw_rad,
    }
}

/// An angle in (-π, π].
fn wrap(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t > std::f64::consts::PI {
        t - std::f64::consts::TAU
    } else {
        t
    }
}

#[derive(Debug, Default)]
struct Vehicle {
    /// System and component of the autopilot (from its heartbeat).
    id: Option<(u8, u8)>,
    autopilot: Option<MavAutopilot>,
    heartbeat_at: Option<Instant>,
    armed: bool,
    custom_mode: u32,
    /// North, east, down (m) and their rates (m/s).
    position: Option<[f64; 6]>,
    position_at: Option<Instant>,
    yaw_rad: Option<f64>,
    range_m: Option<(f64, Instant)>,
    /// (command, result, when received)
    acks: Vec<(MavCmd, MavResult, Instant)>,
}

struct Shared {
    conn: Box<dyn MavConnection<MavMessage> + Send + Sync>,
    vehicle: Mutex<Vehicle>,
    /// What the stream sends; None: no stream.
    target: Mutex<Option<NedTarget>>,
    events: Mutex<Vec<String>>,
    stop: AtomicBool,
    started: Instant,
    header: MavHeader,
    address: String,
}

impl Shared {
    fn log(&self, what: String) {
        let line = format!(
            "[mavlink {:7.2} s] {what}",
            self.started.elapsed().as_secs_f64()
        );
        eprintln!("{line}");
        self.events.lock().expect("events").push(line);
    }

    fn send(&self, msg: &MavMessage) -> Result<(), LinkError> {
        self.conn
            .send(&self.header, msg)
            .map(|_| ())
            .map_err(|e| LinkError::Lost(format!("{}: send failed: {e}", self.address)))
    }

    /// Sends the current target once (the stream does it at `setpoint_hz`).
    fn send_setpoint(&self) {
        let target = *self.target.lock().expect("target");
        let id = self.vehicle.lock().expect("vehicle").id;
        if let (Some(t), Some((sys, comp))) = (target, id) {
            // A failed send is noticed by the command that waits for the vehicle.
            let _ = self.send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
                SET_POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: self.time_boot_ms(),
                    target_system: sys,
                    target_component: comp,
                    coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                    type_mask: PositionTargetTypemask::from_bits_retain(TYPE_MASK),
                    x: t.north_m as f32,
                    y: t.east_m as f32,
                    z: t.down_m as f32,
                    yaw: t.yaw_rad as f32,
                    ..Default::default()
                },
            ));
        }
    }

    fn time_boot_ms(&self) -> u32 {
        self.started.elapsed().as_millis() as u32
    }
}

/// A vehicle over MAVLink.
pub struct MavlinkLink {
    shared: Arc<Shared>,
    cfg: MavlinkConfig,
    firmware: Firmware,
    threads: Vec<JoinHandle<()>>,
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn reader(shared: Arc<Shared>) {
    while !shared.stop.load(Ordering::SeqCst) {
        let (h, msg) = match shared.conn.recv() {
            Ok(m) => m,
            // Read timeouts (UDP) and undecodable frames: keep listening.
            Err(_) => continue,
        };
        // System ids above 255 (MAVLink 2 only) cannot be a command's target: not ours.
        let Ok(sys) = u8::try_from(h.system_id) else {
            continue;
        };
        let now = Instant::now();
        let mut v = shared.vehicle.lock().expect("vehicle");
        // Only the autopilot we follow (or, before its heartbeat, any autopilot).
        let from_vehicle = v.id.is_none_or(|(s, _)| s == sys);
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                let vehicle = hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                    && hb.mavtype != MavType::MAV_TYPE_GCS
                    && hb.mavtype != MavType::MAV_TYPE_ONBOARD_CONTROLLER;
                if vehicle && v.id.is_none_or(|id| id == (sys, h.component_id)) {
                    if v.id.is_none() {
                        v.id = Some((sys, h.component_id));
                        drop(v);
                        shared.log(format!(
                            "vehicle {}/{}: {:?}, {:?}",
                            sys, h.component_id, hb.autopilot, hb.mavtype
                        ));
                        v = shared.vehicle.lock().expect("vehicle");
                    }
                    let armed = hb
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    if armed != v.armed && v.heartbeat_at.is_some() {
                        let s = if armed { "armed" } else { "disarmed" };
                        drop(v);
                        shared.log(format!("vehicle {s}"));
                        v = shared.vehicle.lock().expect("vehicle");
                    }
                    v.autopilot = Some(hb.autopilot);
                    v.heartbeat_at = Some(now);
                    v.armed = armed;
                    v.custom_mode = hb.custom_mode;
                }
            }
            MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                x,
                y,
                z,
                vx,
                vy,
                vz,
                ..
            }) if from_vehicle => {
                v.position = Some([x, y, z, vx, vy, vz].map(|a| a as f64));
                v.position_at = Some(now);
            }
            MavMessage::ATTITUDE(ATTITUDE_DATA { yaw, .. }) if from_vehicle => {
                v.yaw_rad = Some(yaw as f64);
            }
            MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                current_distance,
                orientation,
                ..
            }) if from_vehicle
                && orientation == MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 =>
            {
                v.range_m = Some((current_distance as f64 / 100.0, now));
            }
            MavMessage::COMMAND_ACK(ack) if from_vehicle => {
                v.acks.push((ack.command, ack.result, now));
            }
            _ => {}
        }
    }
}

fn streamer(shared: Arc<Shared>, hz: f64) {
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut next_heartbeat = Instant::now();
    let mut next_setpoint = Instant::now();
    while !shared.stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        if now >= next_heartbeat {
            // A failed send is noticed by the command that waits for its answer.
            let _ = shared.send(&heartbeat());
            next_heartbeat += Duration::from_secs(1);
        }
        if now >= next_setpoint {
            shared.send_setpoint();
            next_setpoint += period;
        }
        let wake = next_heartbeat.min(next_setpoint);
        std::thread::sleep(wake.saturating_duration_since(Instant::now()).min(period));
    }
}

impl MavlinkLink {
    /// Opens `address` (the mavlink crate's strings: `udpin:HOST:PORT`, `udpout:HOST:PORT`,
    /// `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`), waits for the vehicle's heartbeat and
    /// position, and — with `takeoff_m` > 0 — arms, takes control and climbs.
    pub fn connect(address: &str, cfg: MavlinkConfig) -> Result<Self, LinkError> {
        cfg.validate().map_err(LinkError::Refused)?;
        let parsed = ConnectionAddress::parse_address(address)
            .map_err(|e| LinkError::Lost(format!("MAVLink address {address:?}: {e}")))?;
        // A read timeout lets the reader thread see the stop flag (UDP; the others block).
        let parsed = match parsed {
            ConnectionAddress::Udp(u) => {
                ConnectionAddress::Udp(u.read_timeout(Duration::from_millis(100)))
            }
            other => other,
        };
        let conn = parsed
            .connect::<MavMessage>()
            .map_err(|e| LinkError::Lost(format!("MAVLink {address}: {e}")))?;
        let shared = Arc::new(Shared {
            conn: Box::new(conn),
            vehicle: Mutex::new(Vehicle::default()),
            target: Mutex::new(None),
            events: Mutex::new(Vec::new()),
            stop: AtomicBool::new(false),
            started: Instant::now(),
            header: MavHeader {
                system_id: cfg.system_id as u32,
                component_id: cfg.component_id,
                sequence: 0,
            },
            address: address.to_string(),
        });
        let threads = vec![
            std::thread::spawn({
                let s = shared.clone();
                move || reader(s)
            }),
            std::thread::spawn({
                let s = shared.clone();
                let hz = cfg.setpoint_hz;
                move || streamer(s, hz)
            }),
        ];
        let mut link = MavlinkLink {
            shared,
            cfg,
            firmware: cfg.firmware,
            threads,
        };
        link.start()?;
        Ok(link)
    }

    /// Every transition so far, one line each.
    pub fn events(&self) -> Vec<String> {
        self.shared.events.lock().expect("events").clone()
    }

    /// The autopilot dfinfer talks to.
    pub fn firmware(&self) -> Firmware {
        self.firmware
    }

    fn log(&self, what: String) {
        self.shared.log(what)
    }

    fn start(&mut self) -> Result<(), LinkError> {
        let t0 = Instant::now();
        let wait = Duration::from_secs_f64(self.cfg.connect_timeout_s);
        let autopilot = loop {
            if let Some(a) = self.shared.vehicle.lock().expect("vehicle").autopilot {
                break a;
            }
            if t0.elapsed() > wait {
                return Err(LinkError::Lost(format!(
                    "no vehicle heartbeat on {} in {} s",
                    self.shared.address, self.cfg.connect_timeout_s
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        self.firmware = match (self.cfg.firmware, autopilot) {
            (Firmware::Auto, MavAutopilot::MAV_AUTOPILOT_PX4) => Firmware::Px4,
            (Firmware::Auto, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA) => Firmware::Ardupilot,
            (Firmware::Auto, other) => {
                return Err(LinkError::Refused(format!(
                    "the vehicle's autopilot is {other:?}: set mavlink.firmware to px4 or ardupilot"
                )));
            }
            (f, _) => f,
        };
        self.log(format!("firmware {:?}", self.firmware));
        // Telemetry at 20 Hz: asked once, not waited for (an autopilot that streams it anyway
        // may not answer); what counts is that it comes, checked next.
        for id in [32.0, 30.0] {
            self.send_command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id, 50_000.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                0,
            )?;
        }
        let here = loop {
            if let Some(p) = self.pose() {
                break p;
            }
            if t0.elapsed() > wait {
                return Err(LinkError::Lost(format!(
                    "no LOCAL_POSITION_NED and ATTITUDE from the vehicle in {} s",
                    self.cfg.connect_timeout_s
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let (custom, main) = match self.firmware {
            Firmware::Px4 => ("Offboard", PX4_MAIN_MODE_OFFBOARD),
            _ => ("GUIDED", ARDUCOPTER_MODE_GUIDED),
        };
        let armed = self.shared.vehicle.lock().expect("vehicle").armed;
        if self.cfg.takeoff_m == 0.0 && !armed {
            return Err(LinkError::Refused(
                "the vehicle is disarmed and mavlink.takeoff_m is 0: nothing would fly".into(),
            ));
        }
        let climb = offset_target(
            &here,
            0.0,
            0.0,
            if armed { 0.0 } else { self.cfg.takeoff_m },
        );
        match self.firmware {
            Firmware::Px4 => {
                // PX4 accepts Offboard only once setpoints are streaming.
                self.set_target(here);
                std::thread::sleep(Duration::from_secs_f64(1.0));
                self.set_mode(custom, main)?;
                if !armed {
                    self.arm()?;
                    self.set_target(climb);
                }
            }
            Firmware::Ardupilot | Firmware::Auto => {
                self.set_mode(custom, main)?;
                if !armed {
                    self.arm()?;
                    self.command(
                        MavCmd::MAV_CMD_NAV_TAKEOFF,
                        [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, self.cfg.takeoff_m as f32],
                    )?;
                }
                self.set_target(climb);
            }
        }
        if !armed {
            self.log(format!("climbing to {:.2} m", self.cfg.takeoff_m));
            self.wait_arrival(&climb, self.cfg.takeoff_m)?;
        }
        self.log("in control".into());
        Ok(())
    }

    fn set_mode(&self, name: &str, main: f32) -> Result<(), LinkError> {
        self.log(format!("mode {name}"));
        let flag = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [flag, main, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    fn arm(&self) -> Result<(), LinkError> {
        self.log("arming".into());
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Streams `t` from now on, its first message at once — not at the stream's next tick:
    /// the capture-to-setpoint latency should not wait, and whatever comes next (a land
    /// command after a hold) must find the vehicle holding.
    fn set_target(&self, t: NedTarget) {
        *self.shared.target.lock().expect("target") = Some(t);
        self.shared.send_setpoint();
    }

    /// Sends a COMMAND_LONG once (`confirmation` counts the tries, from 0).
    fn send_command(&self, cmd: MavCmd, p: [f32; 7], confirmation: u32) -> Result<(), LinkError> {
        let (sys, comp) = self
            .shared
            .vehicle
            .lock()
            .expect("vehicle")
            .id
            .ok_or_else(|| LinkError::Lost("no vehicle heartbeat yet".into()))?;
        self.shared
            .send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p[0],
                param2: p[1],
                param3: p[2],
                param4: p[3],
                param5: p[4],
                param6: p[5],
                param7: p[6],
                command: cmd,
                target_system: sys,
                target_component: comp,
                confirmation: confirmation.min(255) as u8,
            }))
    }

    /// Sends a COMMAND_LONG and waits for its COMMAND_ACK: accepted → Ok; in progress → keep
    /// waiting; temporarily rejected or no answer → send again (up to `command_attempts`);
    /// denied, unsupported or failed → refused.
    fn command(&self, cmd: MavCmd, p: [f32; 7]) -> Result<(), LinkError> {
        let wait = Duration::from_secs_f64(self.cfg.ack_timeout_s);
        let mut last = "no answer".to_string();
        for attempt in 0..self.cfg.command_attempts {
            let sent = Instant::now();
            self.send_command(cmd, p, attempt)?;
            let mut deadline = sent + wait;
            loop {
                let result = {
                    let v = self.shared.vehicle.lock().expect("vehicle");
                    v.acks
                        .iter()
                        .rev()
                        .find(|(c, _, at)| *c == cmd && *at >= sent)
                        .map(|(_, r, at)| (*r, *at))
                };
                match result {
                    Some((MavResult::MAV_RESULT_ACCEPTED, _)) => return Ok(()),
                    Some((MavResult::MAV_RESULT_IN_PROGRESS, at)) => {
                        deadline = deadline.max(at + wait)
                    }
                    Some((MavResult::MAV_RESULT_TEMPORARILY_REJECTED, _)) => {
                        last = "temporarily rejected".into();
                        // Try again after the wait.
                    }
                    Some((r, _)) => {
                        let e = format!("{cmd:?}: {r:?}");
                        self.log(format!("refused: {e}"));
                        return Err(LinkError::Refused(e));
                    }
                    None => {}
                }
                if Instant::now() >= deadline {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            self.log(format!(
                "{cmd:?}: {last} (try {} of {})",
                attempt + 1,
                self.cfg.command_attempts
            ));
        }
        let e = format!("{cmd:?}: {last} after {} tries", self.cfg.command_attempts);
        Err(LinkError::Refused(e))
    }

    /// The latest position and heading, if both have come.
    fn pose(&self) -> Option<NedTarget> {
        let v = self.shared.vehicle.lock().expect("vehicle");
        let p = v.position?;
        Some(NedTarget {
            north_m: p[0],
            east_m: p[1],
            down_m: p[2],
            yaw_rad: v.yaw_rad?,
        })
    }

    /// Why the link is not usable now, if it is not.
    fn health(&self) -> Option<String> {
        let v = self.shared.vehicle.lock().expect("vehicle");
        let hb = v
            .heartbeat_at
            .map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
        if hb > self.cfg.heartbeat_timeout_s {
            return Some(format!("no vehicle heartbeat for {hb:.1} s"));
        }
        let pos = v
            .position_at
            .map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
        if pos > self.cfg.telemetry_timeout_s {
            return Some(format!("no position telemetry for {pos:.1} s"));
        }
        None
    }

    /// Holds where the vehicle is (or was last seen) and reports the link lost.
    fn hold_lost(&self, why: String) -> LinkError {
        if let Some(p) = self.pose() {
            self.set_target(p);
        }
        self.log(format!("link lost: {why}; holding"));
        LinkError::Lost(why)
    }

    /// Streams `t` until the vehicle is there and settled.
    fn go_to(&self, t: NedTarget, length_m: f64) -> Result<(), LinkError> {
        self.set_target(t);
        self.wait_arrival(&t, length_m)
    }

    fn wait_arrival(&self, t: &NedTarget, length_m: f64) -> Result<(), LinkError> {
        let limit = self.cfg.move_margin_s + length_m / self.cfg.min_speed_mps;
        let t0 = Instant::now();
        loop {
            if let Some(why) = self.health() {
                return Err(self.hold_lost(why));
            }
            if let Some(p) = self.pose() {
                let v = self.shared.vehicle.lock().expect("vehicle").position;
                let speed = v.map_or(f64::INFINITY, |v| {
                    (v[3] * v[3] + v[4] * v[4] + v[5] * v[5]).sqrt()
                });
                let dist = ((p.north_m - t.north_m).powi(2)
                    + (p.east_m - t.east_m).powi(2)
                    + (p.down_m - t.down_m).powi(2))
                .sqrt();
                let dyaw = wrap(p.yaw_rad - t.yaw_rad).abs().to_degrees();
                if dist < self.cfg.arrival_m
                    && dyaw < self.cfg.arrival_deg
                    && speed < self.cfg.settle_mps
                {
                    return Ok(());
                }
                if t0.elapsed().as_secs_f64() > limit {
                    self.set_target(p);
                    let e = format!(
                        "not there after {limit:.0} s: {dist:.2} m and {dyaw:.0}° off; holding"
                    );
                    self.log(e.clone());
                    return Err(LinkError::Refused(e));
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl VehicleLink for MavlinkLink {
    fn execute(&mut self, cmd: &Command) -> Result<(), LinkError> {
        if let Command::Land = cmd {
            // The firmware's own land mode first (PX4 AUTO.LAND, ArduPilot LAND: what both
            // and MAVSDK's ActionServer answer), then MAV_CMD_NAV_LAND.
            let (name, p) = match self.firmware {
                Firmware::Px4 => ("AUTO.LAND", [PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LAND]),
                _ => ("LAND", [ARDUCOPTER_MODE_LAND, 0.0]),
            };
            self.log(format!("landing: mode {name}"));
            let flag = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
            let r = self
                .command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [flag, p[0], p[1], 0.0, 0.0, 0.0, 0.0],
                )
                .or_else(|e| {
                    self.log(format!("land mode: {e}; MAV_CMD_NAV_LAND"));
                    self.command(
                        MavCmd::MAV_CMD_NAV_LAND,
                        [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, 0.0],
                    )
                });
            if r.is_ok() {
                // The autopilot lands on its own; a stream would fight it (ArduPilot) or be
                // ignored (PX4).
                *self.shared.target.lock().expect("target") = None;
            }
            return r;
        }
        if let Command::Hover = cmd {
            if let Some(why) = self.health() {
                return Err(self.hold_lost(why));
            }
            let p = self
                .pose()
                .ok_or_else(|| self.hold_lost("no position yet".into()))?;
            self.log("hover".into());
            return self.go_to(p, 0.0);
        }
        if let Some(why) = self.health() {
            return Err(self.hold_lost(why));
        }
        let here = self
            .pose()
            .ok_or_else(|| self.hold_lost("no position yet".into()))?;
        match *cmd {
            Command::Slide { right_m } => {
                self.log(format!("slide {right_m:+.2} m"));
                self.go_to(offset_target(&here, 0.0, right_m, 0.0), right_m.abs())
            }
            Command::Turn { yaw_deg } => {
                self.log(format!("turn {yaw_deg:+.0}°"));
                let t = NedTarget {
                    yaw_rad: wrap(here.yaw_rad + yaw_deg.to_radians()),
                    ..here
                };
                self.go_to(t, 0.0)
            }
            Command::Leg {
                forward_m,
                right_m,
                up_m,
                yaw_deg,
            } => {
                let yaw = wrap(here.yaw_rad + yaw_deg.to_radians());
                let len = (forward_m * forward_m + right_m * right_m + up_m * up_m).sqrt();
                self.log(format!(
                    "leg {forward_m:.2} m forward, {right_m:+.2} right, {up_m:+.2} up, heading {yaw_deg:+.0}°"
                ));
                // Nose first: turn, then fly.
                self.go_to(
                    NedTarget {
                        yaw_rad: yaw,
                        ..here
                    },
                    0.0,
                )?;
                let t = NedTarget {
                    yaw_rad: yaw,
                    ..offset_target(&here, forward_m, right_m, up_m)
                };
                self.go_to(t, len)
            }
            Command::Hover | Command::Land => unreachable!("handled above"),
        }
    }

    fn odometry(&mut self) -> Option<Odometry> {
        let p = self.pose()?;
        let range = self
            .shared
            .vehicle
            .lock()
            .expect("vehicle")
            .range_m
            .filter(|(_, at)| at.elapsed().as_secs_f64() < 1.0)
            .map(|(r, _)| r);
        Some(Odometry {
            // East, north, up: the loop's x, y, z up.
            position_m: [p.east_m, p.north_m, -p.down_m],
            yaw_deg: p.yaw_rad.to_degrees(),
            // A downward range finder, else the height above the local origin.
            height_m: Some(range.unwrap_or(-p.down_m)),
        })
    }

    fn describe(&self) -> String {
        format!("mavlink:{} ({:?})", self.shared.address, self.firmware)
    }
}

impl Drop for MavlinkLink {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            // UDP readers wake every 100 ms; a blocking TCP or serial read is left to end
            // with the process.
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn body_offsets_become_local_ned_targets() {
        // Heading 90° (east): forward is east, right is south. Worked by hand.
        let at = NedTarget {
            north_m: 10.0,
            east_m: -2.0,
            down_m: -1.5,
            yaw_rad: std::f64::consts::FRAC_PI_2,
        };
        let t = offset_target(&at, 5.0, -0.25, 0.5);
        assert!((t.north_m - 10.25).abs() < 1e-12, "{t:?}");
        assert!((t.east_m - 3.0).abs() < 1e-12, "{t:?}");
        assert!((t.down_m + 2.0).abs() < 1e-12, "{t:?}");
        assert_eq!(t.yaw_rad, at.yaw_rad);
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap(-0.25) + 0.25).abs() < 1e-12);
    }

    #[test]
    fn type_mask_uses_position_and_yaw_only() {
        let m = PositionTargetTypemask::from_bits_retain(TYPE_MASK);
        for used in [
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE,
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE,
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE,
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE,
        ] {
            assert!(!m.contains(used), "{used:?} must be used");
        }
        for ignored in [
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE,
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE,
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        ] {
            assert!(m.contains(ignored), "{ignored:?} must be ignored");
        }
        assert_eq!(TYPE_MASK, 2552);
    }

    #[test]
    fn bad_settings_are_named() {
        let bad = MavlinkConfig {
            setpoint_hz: 2.0,
            ..MavlinkConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("setpoint_hz"));
        let bad = MavlinkConfig {
            heartbeat_timeout_s: f64::NAN,
            ..MavlinkConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("heartbeat_timeout_s"));
        assert!(MavlinkConfig::default().validate().is_ok());
        let e = MavlinkLink::connect("carrier-pigeon:1", MavlinkConfig::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("carrier-pigeon"), "{e}");
    }

    #[test]
    fn no_vehicle_is_a_timeout_naming_the_address() {
        let cfg = MavlinkConfig {
            connect_timeout_s: 0.3,
            ..MavlinkConfig::default()
        };
        // A port nobody listens on.
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = format!("udpout:{}", sock.local_addr().unwrap());
        drop(sock);
        let t = Instant::now();
        let e = MavlinkLink::connect(&addr, cfg).err().unwrap();
        assert!(e.to_string().contains("no vehicle heartbeat"), "{e}");
        assert!(e.to_string().contains(&addr[7..]), "{e}");
        assert!(t.elapsed() < Duration::from_secs(3));
    }
}
