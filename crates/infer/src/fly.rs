//! The flight loop (§3, §5): frame A; the sideways move; frame B; the move verified from the
//! images (deepfly-stereo's estimate) and from odometry where the link has it; the cycle
//! ([`crate::pipeline`]); then a leg of about 5 m towards the waypoint, and again.
//!
//! A failed move is retried, then the vehicle holds and lands. A network failure (boxes out
//! of order, §6.1) or no navigable space makes it hover and take the pair again; after
//! `reacquire` such cycles it turns in place (or lands, per config), and after a full turn
//! without a way out it lands. A source that stops, a frame of the wrong size or a lost link
//! end the flight in the safest state the link still takes (hover, then land). Ctrl-C: hover
//! and land.
//!
//! Frames come from a [`FrameSource`] and commands go to a [`VehicleLink`]: image files, a
//! recorded folder and the simulator here; cameras and MAVLink vehicles behind the same two
//! traits. A simulator can also judge each decision against the truth ([`Oracle`]).

use crate::pipeline::{CycleError, CycleOutput, Pipeline, StageTimes};
use deepfly_core::FrameSize;
use image::GrayImage;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};

/// A camera frame and when it was captured (seconds on the source's clock).
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: GrayImage,
    pub time_s: f64,
}

/// Why a source gave no frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("the source has no more frames")]
    Ended,
    #[error("the source stopped: {0}")]
    Lost(String),
    #[error("unusable frame: {0}")]
    Bad(String),
}

/// Where frames come from.
pub trait FrameSource {
    /// The next frame (blocks until there is one or the source gives up).
    fn grab(&mut self) -> Result<Frame, SourceError>;
    /// For the log: what this source is.
    fn describe(&self) -> String;
    /// Frames are live camera frames timed on [`crate::clock`] (so the loop can measure the
    /// latency from capture to command); files, recordings and the simulator are not.
    fn live(&self) -> bool {
        false
    }
}

/// What the loop asks of the vehicle. Offsets are in the body frame at the time of the
/// command (forward, right, up; metres), headings relative (degrees, positive = turn right),
/// as MAVLink's body-offset setpoints are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum Command {
    /// The sideways move of §3.1 (negative = to the left).
    Slide {
        right_m: f64,
    },
    /// A leg: turn by `yaw_deg`, then fly the offset (given in the body frame before the
    /// turn), nose first.
    Leg {
        forward_m: f64,
        right_m: f64,
        up_m: f64,
        yaw_deg: f64,
    },
    /// Turn in place.
    Turn {
        yaw_deg: f64,
    },
    Hover,
    Land,
}

/// Where the vehicle says it is: a local frame (x, y, z up; metres) and heading (degrees,
/// clockwise).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub position_m: [f64; 3],
    pub yaw_deg: f64,
    /// Height above whatever is below (an altimeter: the Bebop's ultrasound), metres.
    pub height_m: Option<f64>,
}

/// Why a command did not complete.
#[derive(Debug, Clone, thiserror::Error)]
pub enum LinkError {
    #[error("link lost: {0}")]
    Lost(String),
    #[error("command refused: {0}")]
    Refused(String),
    /// The vehicle hit something (a simulator knows; a real link may report a crash).
    #[error("collision: {0}")]
    Crashed(String),
}

/// Where commands go.
pub trait VehicleLink {
    /// Carries out `cmd`, returning when it is done (arrived and settled).
    fn execute(&mut self, cmd: &Command) -> Result<(), LinkError>;
    /// The vehicle's own position estimate, if the link has one.
    fn odometry(&mut self) -> Option<Odometry>;
    fn describe(&self) -> String;
}

/// Ground truth about each decision, from a simulator.
pub trait Oracle {
    /// The map the cycle would have seen with perfect stereo (the true disparity of its
    /// rectified left view, normalised as the pipeline does).
    fn true_map(&mut self, cycle: &CycleOutput, pipeline: &Pipeline) -> Option<GrayImage>;
    /// Whether flying `cmd` from where the vehicle is now would hit nothing.
    fn leg_clear(&mut self, cmd: &Command) -> Option<bool>;
}

/// What to do when the way is shut (`reacquire` cycles without a way forward).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WhenStuck {
    /// Turn in place by `turn_deg` and look again; land after a full turn.
    Turn,
    Land,
}

/// The loop's settings (`[fly]` in a TOML file; `--legs` and friends override).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlyConfig {
    /// Legs to fly before landing.
    pub legs: usize,
    /// Length of the sideways move, metres (§3.1: about 25 cm).
    pub slide_m: f64,
    /// Slide to the left (the paper's right-to-left move), else to the right.
    pub leftward: bool,
    /// Length of a leg, metres (§3.2: "about 5 meters").
    pub leg_m: f64,
    /// Largest climb or descent angle of a leg, degrees (the waypoint's elevation is
    /// followed up to this).
    pub max_climb_deg: f64,
    /// With odometry: a leg's climb or descent is cut so that it ends between these heights
    /// above the ground (the altimeter's height; else above the take-off point), metres:
    /// under a forest's canopy, below a ceiling, clear of the floor.
    pub min_altitude_m: f64,
    pub max_altitude_m: f64,
    /// With odometry: the measured sideways move must be within this fraction of `slide_m`.
    pub slide_tolerance: f64,
    /// A failed move is retried this many times before the vehicle holds and lands.
    pub move_retries: usize,
    /// Cycles without a way forward (network failure, no navigable space) before `when_stuck`.
    pub reacquire: usize,
    pub when_stuck: WhenStuck,
    /// Turn in place by this much when stuck, degrees.
    pub turn_deg: f64,
    /// A hard limit on cycles (a loop that never flies a leg still ends).
    pub max_cycles: usize,
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            legs: 8,
            slide_m: 0.25,
            leftward: true,
            leg_m: 5.0,
            max_climb_deg: 30.0,
            min_altitude_m: 0.6,
            max_altitude_m: 2.5,
            slide_tolerance: 0.5,
            move_retries: 2,
            reacquire: 1,
            when_stuck: WhenStuck::Turn,
            turn_deg: 60.0,
            max_cycles: 40,
        }
    }
}

impl FlyConfig {
    /// Checks the values a config file may have got wrong; names the key.
    pub fn validate(&self) -> Result<(), String> {
        let pos = [
            ("slide_m", self.slide_m),
            ("leg_m", self.leg_m),
            ("turn_deg", self.turn_deg),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("fly.{k} must be a positive number, got {v}"));
            }
        }
        if !(0.0..=60.0).contains(&self.max_climb_deg) {
            return Err(format!(
                "fly.max_climb_deg must be in [0, 60], got {}",
                self.max_climb_deg
            ));
        }
        if !(self.min_altitude_m.is_finite()
            && self.max_altitude_m.is_finite()
            && self.min_altitude_m < self.max_altitude_m)
        {
            return Err(format!(
                "fly.min_altitude_m ({}) must be below fly.max_altitude_m ({})",
                self.min_altitude_m, self.max_altitude_m
            ));
        }
        if !(self.slide_tolerance > 0.0 && self.slide_tolerance < 1.0) {
            return Err(format!(
                "fly.slide_tolerance must be in (0, 1), got {}",
                self.slide_tolerance
            ));
        }
        if self.turn_deg > 180.0 {
            return Err(format!(
                "fly.turn_deg must be at most 180, got {}",
                self.turn_deg
            ));
        }
        if self.max_cycles == 0 {
            return Err("fly.max_cycles must be at least 1".into());
        }
        Ok(())
    }

    /// The slide as a command.
    pub fn slide(&self) -> Command {
        Command::Slide {
            right_m: if self.leftward {
                -self.slide_m
            } else {
                self.slide_m
            },
        }
    }

    /// A leg of `leg_m` along a bearing from the camera (radians; yaw right, pitch up), the
    /// climb limited to `max_climb_deg` and, when the altitude is known, to the altitude band;
    /// the vehicle turns to face where it goes.
    pub fn leg(&self, yaw_rad: f64, pitch_rad: f64, altitude_m: Option<f64>) -> Command {
        let p = pitch_rad.clamp(
            -self.max_climb_deg.to_radians(),
            self.max_climb_deg.to_radians(),
        );
        let level = self.leg_m * p.cos();
        let mut up = self.leg_m * p.sin();
        if let Some(z) = altitude_m {
            up = up.clamp(self.min_altitude_m - z, self.max_altitude_m - z);
        }
        Command::Leg {
            forward_m: level * yaw_rad.cos(),
            right_m: level * yaw_rad.sin(),
            up_m: up,
            yaw_deg: yaw_rad.to_degrees(),
        }
    }
}

/// Set by Ctrl-C: the loop hovers and lands at its next step.
pub static STOP: AtomicBool = AtomicBool::new(false);

/// How a cycle ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// A leg was flown.
    Leg,
    /// The move failed (image estimate or odometry): retried or landed. Failure (1).
    TranslationFailed,
    /// Boxes out of order (§6.1): hover. Failure (2).
    NetworkFailure,
    /// No navigable space: hover.
    NoSpace,
    /// The leg hit something.
    Collision,
    /// The flight ended during this cycle (source, link, stop).
    Aborted,
}

/// The truth's verdict on one decision (simulator only).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Verdict {
    /// The decision was right: a leg that hits nothing, or staying put where perfect stereo
    /// gives the planner no clear way either.
    pub success: bool,
    /// Paper Table 1: 1 = translation/disparity (the failure goes away with the true map),
    /// 2 = the planner/network (it does not); absent on success.
    pub failure: Option<u8>,
    /// Whether the decided leg (if any) was clear.
    pub leg_clear: Option<bool>,
    /// Whether the planner on the true map would have flown a clear leg.
    pub truth_leg_clear: Option<bool>,
}

/// One cycle, as logged (a JSON line).
#[derive(Debug, Clone, Serialize)]
pub struct CycleRecord {
    pub cycle: usize,
    /// Source time of frame A and B.
    pub frames_s: [f64; 2],
    pub outcome: Outcome,
    /// Why, in words, for anything but a leg.
    pub reason: Option<String>,
    /// The image estimate of the move (direction, rotation, inliers, ...).
    pub motion: Option<serde_json::Value>,
    /// Sideways move measured by odometry, metres (negative = left).
    pub odometry_slide_m: Option<f64>,
    /// The decision (boxes, order, waypoint with bearing).
    pub decision: Option<serde_json::Value>,
    pub command: Option<Command>,
    pub verdict: Option<Verdict>,
    pub timings_ms: Option<StageTimes>,
    /// Live sources: frame B's capture to the command, milliseconds (the end-to-end latency).
    pub latency_ms: Option<f64>,
}

/// How the flight ended.
#[derive(Debug, Clone, Serialize)]
pub struct FlightEnd {
    pub legs: usize,
    pub cycles: usize,
    /// Why it stopped, in words.
    pub reason: String,
    /// The last command that was accepted when it stopped (`land` on a normal end).
    pub final_command: Option<Command>,
    pub collided: bool,
}

/// Callbacks the loop calls after each cycle (logging, recording, progress).
pub trait Observer {
    fn cycle(
        &mut self,
        record: &CycleRecord,
        frames: Option<(&GrayImage, &GrayImage)>,
        out: Option<&CycleOutput>,
    );
    fn event(&mut self, text: &str);
}

/// Sideways displacement between two odometry readings in the body frame of the first
/// (metres, positive = right).
pub fn odometry_slide(a: &Odometry, b: &Odometry) -> f64 {
    let (dx, dy) = (
        b.position_m[0] - a.position_m[0],
        b.position_m[1] - a.position_m[1],
    );
    // Heading clockwise from +y (north): right = (cos, -sin).
    let yaw = a.yaw_deg.to_radians();
    dx * yaw.cos() - dy * yaw.sin()
}

/// Flies until `cfg.legs` legs are flown or something ends the flight; lands at the end.
pub fn fly(
    cfg: &FlyConfig,
    pipeline: &mut Pipeline,
    source: &mut dyn FrameSource,
    link: &mut dyn VehicleLink,
    mut oracle: Option<&mut dyn Oracle>,
    observer: &mut dyn Observer,
) -> FlightEnd {
    let size = pipeline.intrinsics.size;
    let mut legs = 0;
    let mut cycles = 0;
    let mut move_failures = 0;
    let mut stuck = 0;
    let mut turned = 0.0;
    let end = |reason: String,
               link: &mut dyn VehicleLink,
               collided: bool,
               legs,
               cycles,
               observer: &mut dyn Observer| {
        observer.event(&format!("ending the flight: {reason}"));
        let mut last = None;
        for cmd in [Command::Hover, Command::Land] {
            match link.execute(&cmd) {
                Ok(()) => last = Some(cmd),
                Err(e) => observer.event(&format!("{cmd:?} failed: {e}")),
            }
        }
        FlightEnd {
            legs,
            cycles,
            reason,
            final_command: last,
            collided,
        }
    };
    // Ends the flight: hover, land, and say why.
    macro_rules! stop {
        ($reason:expr, $collided:expr) => {
            return end($reason, link, $collided, legs, cycles, observer)
        };
    }
    if let Err(e) = link.execute(&Command::Hover) {
        stop!(format!("the vehicle does not answer: {e}"), false);
    }
    loop {
        if legs >= cfg.legs {
            stop!(format!("{legs} legs flown"), false);
        }
        if cycles >= cfg.max_cycles {
            stop!(
                format!(
                    "{cycles} cycles (fly.max_cycles) without reaching {} legs",
                    cfg.legs
                ),
                false
            );
        }
        if STOP.load(Ordering::SeqCst) {
            stop!("stopped (Ctrl-C)".into(), false);
        }
        cycles += 1;
        let mut rec = CycleRecord {
            cycle: cycles,
            frames_s: [f64::NAN; 2],
            outcome: Outcome::Aborted,
            reason: None,
            motion: None,
            odometry_slide_m: None,
            decision: None,
            command: None,
            verdict: None,
            timings_ms: None,
            latency_ms: None,
        };
        // Frame A, the move, frame B.
        let grab = |source: &mut dyn FrameSource| -> Result<Frame, String> {
            let f = source
                .grab()
                .map_err(|e| format!("{}: {e}", source.describe()))?;
            let got = FrameSize::new(f.image.width(), f.image.height());
            if got != size {
                return Err(format!(
                    "{}: frame is {got}, the calibration is for {size}",
                    source.describe()
                ));
            }
            Ok(f)
        };
        let a = match grab(source) {
            Ok(f) => f,
            Err(e) => {
                rec.reason = Some(e.clone());
                observer.cycle(&rec, None, None);
                stop!(e, false);
            }
        };
        let odo_a = link.odometry();
        let slide = cfg.slide();
        if let Err(e) = link.execute(&slide) {
            let collided = matches!(e, LinkError::Crashed(_));
            rec.outcome = if collided {
                Outcome::Collision
            } else {
                Outcome::Aborted
            };
            rec.command = Some(slide);
            rec.reason = Some(e.to_string());
            observer.cycle(&rec, None, None);
            stop!(format!("during the sideways move: {e}"), collided);
        }
        let b = match grab(source) {
            Ok(f) => f,
            Err(e) => {
                rec.reason = Some(e.clone());
                observer.cycle(&rec, None, None);
                stop!(e, false);
            }
        };
        rec.frames_s = [a.time_s, b.time_s];
        let odo_b = link.odometry();
        let mut move_failed = None;
        if let (Some(oa), Some(ob)) = (odo_a, odo_b) {
            let s = odometry_slide(&oa, &ob);
            rec.odometry_slide_m = Some(s);
            let want = match slide {
                Command::Slide { right_m } => right_m,
                _ => unreachable!(),
            };
            if (s - want).abs() > cfg.slide_tolerance * want.abs() {
                move_failed = Some(format!(
                    "odometry measured a {s:+.3} m sideways move, {want:+.3} m was commanded"
                ));
            }
        }
        let out = match move_failed {
            Some(why) => Err(why),
            None => match pipeline.run(&a.image, &b.image, false) {
                // The images say which way the camera went: the other way is a failed move
                // (a gust, a wrong sign somewhere), whatever the map would look like.
                Ok(o) if o.estimate.is_some_and(|e| e.second_is_left != cfg.leftward) => {
                    Err(format!(
                        "the images show a move to the {}, the command was to the {}",
                        if cfg.leftward { "right" } else { "left" },
                        if cfg.leftward { "left" } else { "right" }
                    ))
                }
                Ok(o) => Ok(o),
                Err(CycleError::Translation(e)) => Err(format!("translation failed: {e}")),
                Err(e) => {
                    rec.reason = Some(e.to_string());
                    observer.cycle(&rec, Some((&a.image, &b.image)), None);
                    stop!(format!("the cycle failed: {e}"), false);
                }
            },
        };
        let out = match out {
            Ok(o) => {
                move_failures = 0;
                o
            }
            Err(why) => {
                move_failures += 1;
                rec.outcome = Outcome::TranslationFailed;
                rec.reason = Some(why.clone());
                // A failed move is failure (1) whatever the truth (judged flights only).
                rec.verdict = oracle.is_some().then_some(Verdict {
                    success: false,
                    failure: Some(1),
                    leg_clear: None,
                    truth_leg_clear: None,
                });
                observer.cycle(&rec, Some((&a.image, &b.image)), None);
                if move_failures > cfg.move_retries {
                    stop!(
                        format!("the sideways move failed {move_failures} times in a row"),
                        false
                    );
                }
                observer.event(&format!("{why}; trying the move again"));
                let _ = link.execute(&Command::Hover);
                continue;
            }
        };
        rec.motion = out.estimate.map(|e| serde_json::json!(e));
        rec.timings_ms = Some(out.times);
        let k = pipeline.intrinsics.scaled_to(out.decision.frame);
        rec.decision = Some(out.decision.json(&k));
        let altitude = odo_b.map(|o| o.height_m.unwrap_or(o.position_m[2]));
        let cmd = out.decision.go().map(|aim| {
            let b = pipeline.bearing(&out.decision, aim);
            cfg.leg(b.yaw_rad, b.pitch_rad, altitude)
        });
        // The truth's verdict, before the vehicle moves.
        if let Some(o) = oracle.as_deref_mut() {
            rec.verdict = Some(judge(o, cfg, pipeline, &out, cmd, altitude));
        }
        if source.live() {
            rec.latency_ms = Some((crate::clock::now_s() - b.time_s) * 1e3);
        }
        match cmd {
            Some(cmd) => {
                rec.command = Some(cmd);
                match link.execute(&cmd) {
                    Ok(()) => {
                        legs += 1;
                        stuck = 0;
                        turned = 0.0;
                        rec.outcome = Outcome::Leg;
                        observer.cycle(&rec, Some((&a.image, &b.image)), Some(&out));
                    }
                    Err(e) => {
                        let collided = matches!(e, LinkError::Crashed(_));
                        rec.outcome = if collided {
                            Outcome::Collision
                        } else {
                            Outcome::Aborted
                        };
                        rec.reason = Some(e.to_string());
                        observer.cycle(&rec, Some((&a.image, &b.image)), Some(&out));
                        stop!(format!("leg {}: {e}", legs + 1), collided);
                    }
                }
            }
            None => {
                let (outcome, why) = match out.decision.order {
                    Err(e) => (
                        Outcome::NetworkFailure,
                        format!("network failure (§6.1): {e}"),
                    ),
                    Ok(()) => (Outcome::NoSpace, "no navigable space".to_string()),
                };
                rec.outcome = outcome;
                rec.reason = Some(why.clone());
                rec.command = Some(Command::Hover);
                observer.cycle(&rec, Some((&a.image, &b.image)), Some(&out));
                if let Err(e) = link.execute(&Command::Hover) {
                    stop!(format!("hovering: {e}"), false);
                }
                stuck += 1;
                if stuck > cfg.reacquire {
                    match cfg.when_stuck {
                        WhenStuck::Land => {
                            stop!(format!("{why}, {stuck} times"), false);
                        }
                        WhenStuck::Turn => {
                            if turned + cfg.turn_deg > 360.0 + 1e-9 {
                                stop!(format!("no way out after turning {turned:.0}°"), false);
                            }
                            let turn = Command::Turn {
                                yaw_deg: cfg.turn_deg,
                            };
                            observer.event(&format!("{why}: turning {:.0}°", cfg.turn_deg));
                            if let Err(e) = link.execute(&turn) {
                                stop!(format!("turning: {e}"), false);
                            }
                            turned += cfg.turn_deg;
                            stuck = 0;
                        }
                    }
                } else {
                    observer.event(&format!("{why}: hovering, taking the pair again"));
                }
            }
        }
    }
}

/// Table 1's classes for one decision: was it right, and if not, would the true map have
/// made it right (then the disparity was at fault, class 1) or not (the planner, class 2)?
fn judge(
    oracle: &mut dyn Oracle,
    cfg: &FlyConfig,
    pipeline: &mut Pipeline,
    out: &CycleOutput,
    cmd: Option<Command>,
    altitude: Option<f64>,
) -> Verdict {
    let leg_clear = cmd.and_then(|c| oracle.leg_clear(&c));
    // What the same planner does on the true map.
    let truth_leg_clear = oracle.true_map(out, pipeline).and_then(|m| {
        let mut t = StageTimes::default();
        let d = pipeline.decide(&m, &mut t).ok()?;
        match d.go() {
            Some(aim) => {
                let b = pipeline.bearing(&d, aim);
                oracle.leg_clear(&cfg.leg(b.yaw_rad, b.pitch_rad, altitude))
            }
            None => Some(false),
        }
    });
    let order_failed = out.decision.order.is_err();
    let (success, failure) = match (cmd, leg_clear) {
        (Some(_), Some(true)) => (true, None),
        (Some(_), _) | (None, _) if order_failed => (false, Some(2)),
        // A leg into something: class 1 if the true map would have found a clear way.
        (Some(_), _) => (
            false,
            Some(if truth_leg_clear == Some(true) { 1 } else { 2 }),
        ),
        // Staying put is right unless perfect stereo gives a clear way.
        (None, _) => match truth_leg_clear {
            Some(true) => (false, Some(1)),
            _ => (true, None),
        },
    };
    Verdict {
        success,
        failure,
        leg_clear,
        truth_leg_clear,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leg_follows_the_bearing() {
        let cfg = FlyConfig::default();
        // 30° right, level: 5 m at 30° → 4.330 forward, 2.5 right.
        let Command::Leg {
            forward_m,
            right_m,
            up_m,
            yaw_deg,
        } = cfg.leg(30f64.to_radians(), 0.0, None)
        else {
            panic!()
        };
        assert!((forward_m - 4.330127).abs() < 1e-5 && (right_m - 2.5).abs() < 1e-9);
        assert!(up_m.abs() < 1e-12 && (yaw_deg - 30.0).abs() < 1e-9);
        // A 40° climb is limited to 30°: up 5·sin 30° = 2.5 m, forward 5·cos 30° = 4.330.
        let Command::Leg {
            up_m, forward_m, ..
        } = cfg.leg(0.0, 40f64.to_radians(), None)
        else {
            panic!()
        };
        assert!((up_m - 2.5).abs() < 1e-9 && (forward_m - 4.330127).abs() < 1e-5);
        // At 2.0 m the band's top (2.5 m) leaves 0.5 m of the climb; at 0.3 m the leg must
        // climb 0.3 m even when the waypoint is below.
        let up = |pitch: f64, z: f64| match cfg.leg(0.0, pitch.to_radians(), Some(z)) {
            Command::Leg { up_m, .. } => up_m,
            _ => panic!(),
        };
        assert!((up(25.0, 2.0) - 0.5).abs() < 1e-12);
        assert!((up(-5.0, 0.3) - 0.3).abs() < 1e-12);
        assert!((up(-5.0, 1.5) + 5.0 * 5f64.to_radians().sin()).abs() < 1e-12);
    }

    #[test]
    fn odometry_slide_is_in_the_body_frame() {
        // Heading east (90°): right is south (−y); a move of 0.25 m north is 0.25 m left.
        let a = Odometry {
            position_m: [1.0, 1.0, 1.5],
            yaw_deg: 90.0,
            height_m: None,
        };
        let b = Odometry {
            position_m: [1.0, 1.25, 1.5],
            ..a
        };
        assert!((odometry_slide(&a, &b) + 0.25).abs() < 1e-12);
        // Heading north: right is +x.
        let a = Odometry { yaw_deg: 0.0, ..a };
        let b = Odometry {
            position_m: [1.3, 1.0, 1.5],
            ..a
        };
        assert!((odometry_slide(&a, &b) - 0.3).abs() < 1e-12);
    }

    /// A source of fixed frames and a link that records what it is told.
    struct Script {
        frames: Vec<GrayImage>,
        next: usize,
    }
    impl FrameSource for Script {
        fn grab(&mut self) -> Result<Frame, SourceError> {
            let f = self
                .frames
                .get(self.next)
                .cloned()
                .ok_or(SourceError::Ended)?;
            self.next += 1;
            Ok(Frame {
                image: f,
                time_s: self.next as f64,
            })
        }
        fn describe(&self) -> String {
            "script".into()
        }
    }
    #[derive(Default)]
    struct Tape(Vec<Command>);
    impl VehicleLink for Tape {
        fn execute(&mut self, cmd: &Command) -> Result<(), LinkError> {
            self.0.push(*cmd);
            Ok(())
        }
        fn odometry(&mut self) -> Option<Odometry> {
            None
        }
        fn describe(&self) -> String {
            "tape".into()
        }
    }
    #[derive(Default)]
    struct Quiet(Vec<Outcome>, Vec<String>);
    impl Observer for Quiet {
        fn cycle(
            &mut self,
            r: &CycleRecord,
            _: Option<(&GrayImage, &GrayImage)>,
            _: Option<&CycleOutput>,
        ) {
            self.0.push(r.outcome);
        }
        fn event(&mut self, t: &str) {
            self.1.push(t.into());
        }
    }

    /// Random 4 px blocks at the Bebop's aspect (features to match, but no motion).
    fn blocks(w: u32, h: u32) -> GrayImage {
        let mut seed = 12345u32;
        let v: Vec<u8> = (0..(w / 4) * (h / 4))
            .map(|_| {
                seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                (seed >> 24) as u8
            })
            .collect();
        GrayImage::from_fn(w, h, |x, y| {
            image::Luma([v[(y / 4 * (w / 4) + x / 4) as usize]])
        })
    }

    fn pipeline(size: FrameSize) -> Pipeline {
        let k = deepfly_core::waypoint::Intrinsics::BEBOP1.scaled_to(size);
        Pipeline::new(
            None,
            crate::pipeline::Planner::Scanline,
            k,
            Default::default(),
        )
        .unwrap()
    }

    #[test]
    fn a_move_that_keeps_failing_ends_in_a_landing() {
        // The same frame before and after every move: the camera "did not move". Two retries
        // (move_retries = 2), then hold and land.
        let f = blocks(320, 184);
        let mut src = Script {
            frames: vec![f; 20],
            next: 0,
        };
        let (mut tape, mut obs) = (Tape::default(), Quiet::default());
        let cfg = FlyConfig::default();
        let end = fly(
            &cfg,
            &mut pipeline(FrameSize::new(320, 184)),
            &mut src,
            &mut tape,
            None,
            &mut obs,
        );
        assert_eq!(obs.0, vec![Outcome::TranslationFailed; 3]);
        let slide = Command::Slide { right_m: -0.25 };
        assert_eq!(
            tape.0,
            vec![
                Command::Hover,
                slide,
                Command::Hover,
                slide,
                Command::Hover,
                slide,
                Command::Hover,
                Command::Land
            ]
        );
        assert_eq!(end.legs, 0);
        assert_eq!(end.final_command, Some(Command::Land));
        assert!(end.reason.contains("failed 3 times"), "{}", end.reason);
    }

    /// Frames of a move to the right while the loop commands the paper's move to the left:
    /// the images give it away, the move counts as failed (retried, then land).
    #[test]
    fn a_move_the_wrong_way_is_a_failed_move() {
        use deepfly_sim::{Camera, Env, Lighting, Pose, World, render};
        let world = World::generate(Env::Forest, 3);
        let k = deepfly_core::waypoint::Intrinsics::BEBOP1;
        let (p, yaw) = world.start;
        let shot = |dx: f64| {
            let pose = Pose::new([p[0] + dx, p[1], p[2]], yaw);
            render(
                &world,
                &Camera {
                    intrinsics: k,
                    pose,
                },
                Lighting::Normal,
                1,
            )
            .image
        };
        // Heading north (yaw 0): +x is to the right.
        assert_eq!(yaw, 0.0);
        let (a, b) = (shot(0.0), shot(0.25));
        let mut src = Script {
            frames: [a, b].iter().cycle().take(6).cloned().collect(),
            next: 0,
        };
        let (mut tape, mut obs) = (Tape::default(), Quiet::default());
        let mut p = Pipeline::new(
            None,
            crate::pipeline::Planner::Labeller,
            k,
            Default::default(),
        )
        .unwrap();
        let end = fly(
            &FlyConfig::default(),
            &mut p,
            &mut src,
            &mut tape,
            None,
            &mut obs,
        );
        assert_eq!(obs.0, vec![Outcome::TranslationFailed; 3]);
        assert!(
            obs.1[0].contains("the images show a move to the right, the command was to the left"),
            "{:?}",
            obs.1
        );
        assert_eq!(end.final_command, Some(Command::Land));
        // The same frames for a loop that slides right: a good move, decided on.
        let mut src = Script {
            frames: vec![shot(0.0), shot(0.25)],
            next: 0,
        };
        let cfg = FlyConfig {
            leftward: false,
            legs: 1,
            ..FlyConfig::default()
        };
        let mut obs = Quiet::default();
        fly(&cfg, &mut p, &mut src, &mut Tape::default(), None, &mut obs);
        assert_ne!(
            obs.0.first(),
            Some(&Outcome::TranslationFailed),
            "{:?}",
            obs.1
        );
    }

    #[test]
    fn a_source_that_stops_or_sends_the_wrong_size_lands_the_vehicle() {
        // One frame, then nothing: the move is made, frame B never comes.
        let mut src = Script {
            frames: vec![blocks(320, 184)],
            next: 0,
        };
        let (mut tape, mut obs) = (Tape::default(), Quiet::default());
        let cfg = FlyConfig::default();
        let end = fly(
            &cfg,
            &mut pipeline(FrameSize::new(320, 184)),
            &mut src,
            &mut tape,
            None,
            &mut obs,
        );
        assert!(end.reason.contains("no more frames"), "{}", end.reason);
        assert_eq!(tape.0.last(), Some(&Command::Land));
        assert_eq!(obs.0, vec![Outcome::Aborted]);
        // A 640x368 frame for a 320x184 calibration: both sizes named, landed, no move made.
        let mut src = Script {
            frames: vec![blocks(640, 368)],
            next: 0,
        };
        let mut tape = Tape::default();
        let end = fly(
            &cfg,
            &mut pipeline(FrameSize::new(320, 184)),
            &mut src,
            &mut tape,
            None,
            &mut obs,
        );
        assert!(
            end.reason.contains("640x368") && end.reason.contains("320x184"),
            "{}",
            end.reason
        );
        assert_eq!(tape.0, vec![Command::Hover, Command::Hover, Command::Land]);
    }

    #[test]
    fn bad_config_values_are_named() {
        let bad = FlyConfig {
            leg_m: -1.0,
            ..FlyConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("fly.leg_m"));
        let bad = FlyConfig {
            slide_tolerance: 1.5,
            ..FlyConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("fly.slide_tolerance"));
        assert!(FlyConfig::default().validate().is_ok());
    }
}
