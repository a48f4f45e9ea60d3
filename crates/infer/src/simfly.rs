//! The simulator as camera, vehicle and judge (`--source sim:forest`): deepfly-sim renders
//! what the camera sees from the vehicle's pose, carries out the commands with its manoeuvre
//! model (the sideways move drifts, wobbles and meets gusts), checks every metre flown for
//! collisions with the world, and knows the true depth of every frame.

use crate::fly::{Command, Frame, FrameSource, LinkError, Odometry, Oracle, VehicleLink};
use crate::pipeline::{CycleOutput, Pipeline};
use deepfly_core::waypoint::Intrinsics;
use deepfly_sim::geom::V3;
use deepfly_sim::manoeuvre::{ManoeuvreConfig, manoeuvre, rng};
use deepfly_sim::synth::rectified_depth;
use deepfly_sim::{Camera, Env, Lighting, Pose, World, render};
use image::GrayImage;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::cell::RefCell;
use std::rc::Rc;

/// The vehicle's radius for collisions, metres (a Bebop 1 is 33 cm across with its hull).
pub const RADIUS_M: f32 = 0.2;
/// Path sampling step for the collision check, metres.
const STEP_M: f64 = 0.05;

/// What happened along the flight, for the trajectory plot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PathPoint {
    pub position: [f64; 3],
    /// "start", "slide", "leg", "turn", "land", "collision".
    pub kind: &'static str,
}

/// The simulated world, vehicle and camera.
pub struct Sim {
    pub world: World,
    pub intrinsics: Intrinsics,
    pub lighting: Lighting,
    pub manoeuvre: ManoeuvreConfig,
    /// The vehicle: level body pose, and the attitude wobble of the last slide (frame B).
    pub pose: Pose,
    wobble: Option<Pose>,
    rng: ChaCha8Rng,
    noise_seed: u64,
    frames: u64,
    /// The last two rendered frames with their poses (A, then B).
    pub last: Vec<(Pose, deepfly_sim::Frame)>,
    pub path: Vec<PathPoint>,
    pub collision: Option<[f64; 3]>,
    pub landed: bool,
    /// Distance flown, metres.
    pub distance_m: f64,
}

impl Sim {
    /// A world of `env` from `seed`, the vehicle at its start.
    pub fn new(env: Env, seed: u64, lighting: Lighting, intrinsics: Intrinsics) -> Sim {
        let world = World::generate(env, seed);
        let (p, yaw) = world.start;
        let pose = Pose::new(p, yaw);
        Sim {
            world,
            intrinsics,
            lighting,
            manoeuvre: ManoeuvreConfig::default(),
            pose,
            wobble: None,
            rng: rng(seed ^ 0x5EED_F1E5),
            noise_seed: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            frames: 0,
            last: Vec::new(),
            path: vec![PathPoint {
                position: p,
                kind: "start",
            }],
            collision: None,
            landed: false,
            distance_m: 0.0,
        }
    }

    /// The camera's pose now (the slide's wobble included).
    fn camera_pose(&self) -> Pose {
        self.wobble.unwrap_or(self.pose)
    }

    /// Moves along the straight line to `to`, stopping at the first sample closer than
    /// [`RADIUS_M`] to a surface; returns where it stopped and whether it collided.
    fn sweep(&self, from: [f64; 3], to: [f64; 3]) -> ([f64; 3], bool) {
        let d: Vec<f64> = (0..3).map(|i| to[i] - from[i]).collect();
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let n = (len / STEP_M).ceil().max(1.0) as usize;
        for s in 1..=n {
            let f = s as f64 / n as f64;
            let p = [from[0] + f * d[0], from[1] + f * d[1], from[2] + f * d[2]];
            if self
                .world
                .clearance(V3::new(p[0] as f32, p[1] as f32, p[2] as f32))
                < RADIUS_M
            {
                return (p, true);
            }
        }
        (to, false)
    }

    /// Where a leg ends and the heading after it; `None` for any other command.
    fn leg_target(&self, cmd: &Command) -> Option<([f64; 3], f64)> {
        let Command::Leg {
            forward_m,
            right_m,
            up_m,
            yaw_deg,
        } = *cmd
        else {
            return None;
        };
        let level = Pose::new(self.pose.position, self.pose.yaw);
        let (f, r, u) = level.axes();
        let p = level.position() + f * forward_m + r * right_m + u * up_m;
        Some((p.into(), self.pose.yaw + yaw_deg.to_radians()))
    }

    fn moved(&mut self, from: [f64; 3], to: [f64; 3]) {
        let d = (0..3)
            .map(|i| (to[i] - from[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        self.distance_m += d;
    }

    fn execute(&mut self, cmd: &Command) -> Result<(), LinkError> {
        if self.collision.is_some() {
            return Err(LinkError::Crashed("the vehicle has crashed".into()));
        }
        if self.landed && !matches!(cmd, Command::Land | Command::Hover) {
            return Err(LinkError::Refused("the vehicle has landed".into()));
        }
        match *cmd {
            Command::Hover => {
                // Settles level where it is.
                self.wobble = None;
                Ok(())
            }
            Command::Land => {
                let from = self.pose.position;
                let to = [from[0], from[1], 0.0];
                self.landed = true;
                self.wobble = None;
                self.pose.position = to;
                self.path.push(PathPoint {
                    position: to,
                    kind: "land",
                });
                Ok(())
            }
            Command::Turn { yaw_deg } => {
                self.wobble = None;
                self.pose.yaw += yaw_deg.to_radians();
                self.path.push(PathPoint {
                    position: self.pose.position,
                    kind: "turn",
                });
                Ok(())
            }
            Command::Slide { right_m } => {
                let cfg = ManoeuvreConfig {
                    baseline_m: right_m.abs(),
                    leftward: right_m < 0.0,
                    ..self.manoeuvre
                };
                let a = Pose::new(self.pose.position, self.pose.yaw);
                let (b, _) = manoeuvre(&a, &cfg, &mut self.rng);
                let from = a.position;
                let (stop, hit) = self.sweep(from, b.position);
                self.moved(from, stop);
                if hit {
                    return self.crash(stop);
                }
                self.pose = Pose::new(b.position, b.yaw);
                self.wobble = Some(b);
                self.path.push(PathPoint {
                    position: b.position,
                    kind: "slide",
                });
                Ok(())
            }
            Command::Leg { .. } => {
                self.wobble = None;
                let (to, yaw) = self.leg_target(cmd).expect("a leg");
                let from = self.pose.position;
                let (stop, hit) = self.sweep(from, to);
                self.moved(from, stop);
                if hit {
                    return self.crash(stop);
                }
                self.pose = Pose::new(to, yaw);
                self.path.push(PathPoint {
                    position: to,
                    kind: "leg",
                });
                Ok(())
            }
        }
    }

    fn crash(&mut self, at: [f64; 3]) -> Result<(), LinkError> {
        self.collision = Some(at);
        self.pose.position = at;
        self.path.push(PathPoint {
            position: at,
            kind: "collision",
        });
        Err(LinkError::Crashed(format!(
            "hit an obstacle at ({:.2}, {:.2}, {:.2}) m",
            at[0], at[1], at[2]
        )))
    }

    fn grab(&mut self) -> Frame {
        let pose = self.camera_pose();
        let cam = Camera {
            intrinsics: self.intrinsics,
            pose,
        };
        self.frames += 1;
        let f = render(
            &self.world,
            &cam,
            self.lighting,
            self.noise_seed ^ self.frames.wrapping_mul(0xD1B5_4A32_D192_ED03),
        );
        let image = f.image.clone();
        self.last.push((pose, f));
        if self.last.len() > 2 {
            self.last.remove(0);
        }
        Frame {
            image,
            // Simulated time: a frame every 2 s (a move takes about that long).
            time_s: 2.0 * self.frames as f64,
        }
    }

    /// The true map of a cycle's rectified left view: the true depth warped by the cycle's
    /// rectification, turned into disparity with the true baseline, normalised as the
    /// pipeline normalises.
    fn true_map(&self, out: &CycleOutput, pipeline: &Pipeline) -> Option<GrayImage> {
        if self.last.len() < 2 {
            return None;
        }
        let (pa, fa) = &self.last[0];
        let (pb, fb) = &self.last[1];
        let left = if out.second_is_left { fb } else { fa };
        let baseline = (0..3)
            .map(|i| (pb.position[i] - pa.position[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let depth = rectified_depth(&left.depth, &self.intrinsics, &out.h_left);
        let fb_ = (self.intrinsics.fx * baseline) as f32;
        let data = depth.iter().map(|&z| fb_ / z).collect();
        let d = deepfly_core::disparity::DisparityMap::new(left.size, data).ok()?;
        Some(deepfly_core::disparity::normalise(&d, &pipeline.normalise))
    }

    fn leg_clear(&self, cmd: &Command) -> Option<bool> {
        self.leg_target(cmd)
            .map(|(to, _)| !self.sweep(self.pose.position, to).1)
    }

    /// Exact position and heading, and the height above the surface below (as an
    /// altimeter measures it).
    pub fn odometry(&self) -> Odometry {
        let p = self.pose.position;
        let o = V3::new(p[0] as f32, p[1] as f32, p[2] as f32);
        let down = deepfly_sim::geom::Ray::new(o, V3::new(0.0, 0.0, -1.0));
        Odometry {
            position_m: p,
            yaw_deg: self.pose.yaw.to_degrees(),
            height_m: self.world.trace(&down, 100.0).map(|h| h.t as f64),
        }
    }
}

/// A shared handle: the camera, the vehicle and the judge are one simulation.
#[derive(Clone)]
pub struct SimHandle(pub Rc<RefCell<Sim>>);

impl SimHandle {
    pub fn new(sim: Sim) -> Self {
        SimHandle(Rc::new(RefCell::new(sim)))
    }
}

impl FrameSource for SimHandle {
    fn grab(&mut self) -> Result<Frame, crate::fly::SourceError> {
        Ok(self.0.borrow_mut().grab())
    }
    fn describe(&self) -> String {
        let s = self.0.borrow();
        format!("sim:{}:{} ({})", s.world.env, s.world.seed, s.lighting)
    }
}

impl VehicleLink for SimHandle {
    fn execute(&mut self, cmd: &Command) -> Result<(), LinkError> {
        self.0.borrow_mut().execute(cmd)
    }
    fn odometry(&mut self) -> Option<Odometry> {
        Some(self.0.borrow().odometry())
    }
    fn describe(&self) -> String {
        "sim vehicle".into()
    }
}

impl Oracle for SimHandle {
    fn true_map(&mut self, out: &CycleOutput, pipeline: &Pipeline) -> Option<GrayImage> {
        self.0.borrow().true_map(out, pipeline)
    }
    fn leg_clear(&mut self, cmd: &Command) -> Option<bool> {
        self.0.borrow().leg_clear(cmd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An open world holding only `objects` (and the ground), the vehicle at (0, 0, 1.5)
    /// heading north.
    fn world_of(objects: Vec<deepfly_sim::world::Object>) -> Sim {
        let mut s = Sim::new(Env::Open, 3, Lighting::Normal, Intrinsics::BEBOP1);
        s.world = World::new(
            Env::Open,
            0,
            objects,
            s.world.ground,
            None,
            s.world.sky,
            s.world.sun,
            s.world.ambient,
            ([0.0, 0.0, 1.5], 0.0),
        );
        s.pose = Pose::new([0.0, 0.0, 1.5], 0.0);
        s
    }

    #[test]
    fn a_leg_goes_where_it_is_told() {
        // Ground only: nothing to hit but it.
        let mut s = world_of(Vec::new());
        // Heading north; 3 m forward and 4 m right = (4, 3) east/north, then turn 90° right.
        s.execute(&Command::Leg {
            forward_m: 3.0,
            right_m: 4.0,
            up_m: 0.5,
            yaw_deg: 90.0,
        })
        .unwrap();
        let p = s.pose.position;
        assert!(
            (p[0] - 4.0).abs() < 1e-9 && (p[1] - 3.0).abs() < 1e-9 && (p[2] - 2.0).abs() < 1e-9
        );
        assert!((s.pose.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((s.distance_m - (25.0f64 + 0.25).sqrt()).abs() < 1e-9);
        // Facing east now: 1 m forward is +x.
        s.execute(&Command::Leg {
            forward_m: 1.0,
            right_m: 0.0,
            up_m: 0.0,
            yaw_deg: 0.0,
        })
        .unwrap();
        assert!((s.pose.position[0] - 5.0).abs() < 1e-9);
        // Flying into the ground is a collision at the first sample within 0.2 m of it.
        let e = s
            .execute(&Command::Leg {
                forward_m: 0.0,
                right_m: 0.0,
                up_m: -3.0,
                yaw_deg: 0.0,
            })
            .unwrap_err();
        assert!(matches!(e, LinkError::Crashed(_)));
        let c = s.collision.unwrap();
        assert!(c[2] < 0.2 && c[2] > 0.15 - 1e-9, "{c:?}");
        assert!(matches!(
            s.execute(&Command::Hover),
            Err(LinkError::Crashed(_))
        ));
    }

    #[test]
    fn a_wall_ahead_blocks_the_leg_and_the_oracle_knows() {
        use deepfly_sim::geom::Shape;
        use deepfly_sim::world::Object;
        let m = deepfly_sim::texture::Material::new(
            deepfly_sim::texture::Texture::Brick,
            0.4,
            1.8,
            0.7,
        );
        // A wall 3 m north of the start, 10 m wide.
        let mut s = world_of(vec![Object {
            shape: Shape::Cuboid {
                min: [-5.0, 3.0, 0.0],
                max: [5.0, 3.3, 4.0],
            },
            material: m,
        }]);
        let ahead = Command::Leg {
            forward_m: 5.0,
            right_m: 0.0,
            up_m: 0.0,
            yaw_deg: 0.0,
        };
        let aside = Command::Leg {
            forward_m: 0.0,
            right_m: -5.0,
            up_m: 0.0,
            yaw_deg: -90.0,
        };
        assert_eq!(s.leg_clear(&ahead), Some(false));
        assert_eq!(s.leg_clear(&aside), Some(true));
        assert!(s.execute(&ahead).is_err());
        // Samples every 0.05 m from y = 0: the first one closer than 0.2 m to the face at
        // y = 3 is y = 2.85 (2.80 is exactly 0.2 m away).
        let c = s.collision.unwrap();
        assert!((c[1] - 2.85).abs() < 1e-9, "{c:?}");
    }
    /// Walled in: a 4 m square room of brick (walls 2 m away, every view a near wall). The
    /// labeller finds no navigable space; with `reacquire` 1 the vehicle hovers twice, turns
    /// 60°, and after six turns (a full circle) lands: 14 cycles, no leg, no collision.
    #[test]
    fn walled_in_the_vehicle_turns_a_full_circle_then_lands() {
        use crate::fly::{FlyConfig, Observer, fly};
        use crate::pipeline::{Pipeline, Planner};
        use deepfly_sim::geom::Shape;
        use deepfly_sim::texture::{Material, Texture};
        use deepfly_sim::world::Object;
        let brick = Material::new(Texture::Brick, 0.45, 1.0, 0.9);
        let wall = |min: [f32; 3], max: [f32; 3]| Object {
            shape: Shape::Cuboid { min, max },
            material: brick,
        };
        let mut sim = world_of(vec![
            wall([-2.3, -2.3, 0.0], [2.3, -2.0, 4.0]),
            wall([-2.3, 2.0, 0.0], [2.3, 2.3, 4.0]),
            wall([-2.3, -2.3, 0.0], [-2.0, 2.3, 4.0]),
            wall([2.0, -2.3, 0.0], [2.3, 2.3, 4.0]),
        ]);
        // An exact slide (no drift, wobble or gust): this checks the loop's logic, not the
        // rectifier.
        sim.manoeuvre = ManoeuvreConfig::exact();
        let h = SimHandle::new(sim);
        let (mut src, mut veh, mut judge) = (h.clone(), h.clone(), h.clone());
        let mut p = Pipeline::new(
            None,
            Planner::Labeller,
            Intrinsics::BEBOP1,
            Default::default(),
        )
        .unwrap();
        struct Outcomes(Vec<crate::fly::Outcome>);
        impl Observer for Outcomes {
            fn cycle(
                &mut self,
                r: &crate::fly::CycleRecord,
                _: Option<(&GrayImage, &GrayImage)>,
                _: Option<&CycleOutput>,
            ) {
                self.0.push(r.outcome);
            }
            fn event(&mut self, _: &str) {}
        }
        let mut obs = Outcomes(Vec::new());
        let cfg = FlyConfig::default();
        let end = fly(&cfg, &mut p, &mut src, &mut veh, Some(&mut judge), &mut obs);
        assert_eq!(end.legs, 0);
        assert!(!end.collided);
        assert!(end.reason.contains("after turning 360"), "{}", end.reason);
        // Fourteen cycles without space (a failed move, retried, would not count towards a
        // turn; flat walls are hard for the motion estimate, so allow for one).
        use crate::fly::Outcome;
        let no_space = obs.0.iter().filter(|o| **o == Outcome::NoSpace).count();
        assert_eq!(no_space, 14, "{:?}", obs.0);
        assert!(
            obs.0
                .iter()
                .all(|o| matches!(o, Outcome::NoSpace | Outcome::TranslationFailed)),
            "{:?}",
            obs.0
        );
        let s = h.0.borrow();
        assert_eq!(s.path.iter().filter(|p| p.kind == "turn").count(), 6);
        assert!(s.landed);
        // Six turns of 60°: facing north again.
        assert!(
            (s.pose.yaw - std::f64::consts::TAU).abs() < 1e-9,
            "{}",
            s.pose.yaw
        );
    }

    /// A live source's cycles carry the capture-to-command latency: at least the cycle's
    /// compute (frame B is taken before it), and not absurdly more.
    #[test]
    fn live_sources_log_the_latency_from_capture_to_command() {
        use crate::fly::{CycleRecord, FlyConfig, Frame, FrameSource, Observer, SourceError, fly};
        use crate::pipeline::{Pipeline, Planner};
        struct Live(SimHandle);
        impl FrameSource for Live {
            fn grab(&mut self) -> Result<Frame, SourceError> {
                let mut f = self.0.grab()?;
                f.time_s = crate::clock::now_s();
                Ok(f)
            }
            fn describe(&self) -> String {
                "live sim".into()
            }
            fn live(&self) -> bool {
                true
            }
        }
        let mut sim = world_of(Vec::new());
        sim.manoeuvre = ManoeuvreConfig::exact();
        let h = SimHandle::new(sim);
        let (mut src, mut veh) = (Live(h.clone()), h.clone());
        let mut p = Pipeline::new(
            None,
            Planner::Labeller,
            Intrinsics::BEBOP1,
            Default::default(),
        )
        .unwrap();
        struct Records(Vec<CycleRecord>);
        impl Observer for Records {
            fn cycle(
                &mut self,
                r: &CycleRecord,
                _: Option<(&GrayImage, &GrayImage)>,
                _: Option<&CycleOutput>,
            ) {
                self.0.push(r.clone());
            }
            fn event(&mut self, _: &str) {}
        }
        let mut obs = Records(Vec::new());
        let cfg = FlyConfig {
            legs: 1,
            ..FlyConfig::default()
        };
        let end = fly(&cfg, &mut p, &mut src, &mut veh, None, &mut obs);
        assert_eq!(end.legs, 1, "{}", end.reason);
        let leg = obs
            .0
            .iter()
            .find(|r| r.outcome == crate::fly::Outcome::Leg)
            .unwrap();
        let latency = leg.latency_ms.expect("a live source's cycle has a latency");
        let compute = leg.timings_ms.unwrap().total;
        assert!(
            latency >= compute && latency < compute + 5_000.0,
            "{latency} vs {compute}"
        );
        // Not live: none.
        let h = SimHandle::new(world_of(Vec::new()));
        let (mut src, mut veh) = (h.clone(), h.clone());
        let mut obs = Records(Vec::new());
        fly(&cfg, &mut p, &mut src, &mut veh, None, &mut obs);
        assert!(obs.0.iter().all(|r| r.latency_ms.is_none()));
    }
}
