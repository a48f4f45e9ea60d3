//! What a flight leaves behind: `cycles.jsonl` (a JSON line per cycle), an overlay PNG per
//! cycle (the map, the boxes, the waypoint), `--record` folders for replay and labelling, the
//! top-down trajectory PNG, and the summary in the layout of the paper's Table 1.

use crate::fly::{CycleRecord, FlightEnd, Observer, Outcome};
use crate::pipeline::{CycleOutput, Decision};
use crate::simfly::{PathPoint, Sim};
use anyhow::{Context, Result};
use deepfly_core::atomic::write_atomic;
use deepfly_core::waypoint::Intrinsics;
use image::GrayImage;
use plotters::prelude::*;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

fn write_png(path: &Path, img: image::DynamicImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding a PNG")?;
    write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// The map with the decision drawn on it: the boxes, the waypoint where the vehicle flies,
/// and a caption saying what it does (`k`: intrinsics for the bearing).
pub fn overlay(map: &GrayImage, d: &Decision, k: &Intrinsics) -> image::RgbImage {
    use deepfly_core::draw;
    let mut img = draw::overlay_boxes(map, &d.boxes, 1.0);
    let (text, colour) = match (d.order, d.go()) {
        (Err(_), _) => (
            "network failure (out of order): hover".to_string(),
            image::Rgb([255, 80, 80]),
        ),
        (Ok(()), None) => (
            "no navigable space: hover".to_string(),
            image::Rgb([255, 200, 0]),
        ),
        (Ok(()), Some(aim)) => {
            draw::waypoint_marker(&mut img, aim.pixel, 1.0);
            let b = k.scaled_to(d.frame).bearing(aim.pixel);
            (
                format!(
                    "go: yaw {:+.1} deg, pitch {:+.1} deg",
                    b.yaw_rad.to_degrees(),
                    b.pitch_rad.to_degrees()
                ),
                image::Rgb([120, 255, 120]),
            )
        }
    };
    draw::caption(&mut img, &text, colour);
    img
}

/// Writes a flight's cycles as they happen.
pub struct FlightLog {
    pub dir: PathBuf,
    jsonl: std::fs::File,
    record: Option<PathBuf>,
    pub records: Vec<CycleRecord>,
    pub events: Vec<String>,
    /// First write error (the flight goes on; the summary reports it).
    pub error: Option<String>,
    prefix: String,
    intrinsics: Intrinsics,
    progress: std::sync::Arc<deepfly_core::progress::Progress>,
}

impl FlightLog {
    /// Logs into `dir` (created); `record`: also keep the frames per cycle there.
    pub fn create(
        dir: &Path,
        record: Option<&Path>,
        prefix: &str,
        intrinsics: Intrinsics,
        progress: std::sync::Arc<deepfly_core::progress::Progress>,
    ) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let p = dir.join("cycles.jsonl");
        let jsonl =
            std::fs::File::create(&p).with_context(|| format!("creating {}", p.display()))?;
        if let Some(r) = record {
            // A recording is data someone will label: never write over an earlier one.
            if std::fs::read_dir(r).is_ok_and(|mut d| d.next().is_some()) {
                anyhow::bail!(
                    "{} already holds a recording; record into another folder",
                    r.display()
                );
            }
            std::fs::create_dir_all(r).with_context(|| format!("creating {}", r.display()))?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            jsonl,
            record: record.map(Path::to_path_buf),
            records: Vec::new(),
            events: Vec::new(),
            error: None,
            prefix: prefix.into(),
            intrinsics,
            progress,
        })
    }

    fn save(
        &mut self,
        rec: &CycleRecord,
        frames: Option<(&GrayImage, &GrayImage)>,
        out: Option<&CycleOutput>,
    ) -> Result<()> {
        let line = serde_json::to_string(rec).expect("records serialise");
        writeln!(self.jsonl, "{line}").context("writing cycles.jsonl")?;
        self.jsonl.flush().context("writing cycles.jsonl")?;
        let ov = out.map(|o| overlay(&o.map, &o.decision, &self.intrinsics));
        if let Some(ov) = &ov {
            write_png(
                &self.dir.join(format!("overlay-{:04}.png", rec.cycle)),
                ov.clone().into(),
            )?;
        }
        if let Some(r) = &self.record {
            let c = r.join(format!("cycle-{:04}", rec.cycle));
            std::fs::create_dir_all(&c).with_context(|| format!("creating {}", c.display()))?;
            if let Some((a, b)) = frames {
                write_png(&c.join("a.png"), a.clone().into())?;
                write_png(&c.join("b.png"), b.clone().into())?;
            }
            if let Some(o) = out {
                write_png(&c.join("map.png"), o.map.clone().into())?;
            }
            if let Some(ov) = &ov {
                write_png(&c.join("overlay.png"), ov.clone().into())?;
            }
            let j = serde_json::to_vec_pretty(rec).expect("records serialise");
            let p = c.join("cycle.json");
            write_atomic(&p, &j).with_context(|| format!("writing {}", p.display()))?;
        }
        Ok(())
    }
}

impl Observer for FlightLog {
    fn cycle(
        &mut self,
        rec: &CycleRecord,
        frames: Option<(&GrayImage, &GrayImage)>,
        out: Option<&CycleOutput>,
    ) {
        if let Err(e) = self.save(rec, frames, out)
            && self.error.is_none()
        {
            self.progress
                .line(&format!("{}warning: {e:#}", self.prefix));
            self.error = Some(format!("{e:#}"));
        }
        let what = match (rec.outcome, rec.command) {
            (Outcome::Leg, Some(crate::fly::Command::Leg { yaw_deg, up_m, .. })) => {
                format!("leg: turn {yaw_deg:+.1}°, climb {up_m:+.2} m")
            }
            _ => format!(
                "{:?}{}",
                rec.outcome,
                rec.reason
                    .as_ref()
                    .map_or(String::new(), |r| format!(": {r}"))
            ),
        };
        let t = rec
            .timings_ms
            .map_or(String::new(), |t| format!(" ({:.0} ms)", t.total));
        let v = match rec.verdict {
            Some(v) if v.success => " ✓".to_string(),
            Some(v) => format!(" ✗ failure ({})", v.failure.unwrap_or(0)),
            None => String::new(),
        };
        self.progress
            .line(&format!("{}cycle {}: {what}{t}{v}", self.prefix, rec.cycle));
        self.records.push(rec.clone());
    }

    fn event(&mut self, text: &str) {
        self.progress.line(&format!("{}{text}", self.prefix));
        self.events.push(text.into());
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One flight's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct FlightSummary {
    pub source: String,
    pub env: Option<String>,
    pub seed: Option<u64>,
    pub lighting: Option<String>,
    pub planner: String,
    pub legs: usize,
    pub cycles: usize,
    pub distance_m: Option<f64>,
    pub collided: bool,
    pub end: String,
    /// Decisions judged by the simulator, and how they went (paper Table 1).
    pub decisions: usize,
    pub successes: usize,
    pub failures_1: usize,
    pub failures_2: usize,
    pub translation_failures: usize,
    pub network_failures: usize,
    pub no_space: usize,
    /// Medians over the flight's cycles.
    pub timings_ms: crate::pipeline::StageTimes,
    pub peak_rss_mb: Option<f64>,
}

impl FlightSummary {
    pub fn new(
        source: String,
        planner: &str,
        end: &FlightEnd,
        records: &[CycleRecord],
        sim: Option<&Sim>,
    ) -> Self {
        let count = |o: Outcome| records.iter().filter(|r| r.outcome == o).count();
        let judged: Vec<_> = records.iter().filter_map(|r| r.verdict).collect();
        let times: Vec<_> = records.iter().filter_map(|r| r.timings_ms).collect();
        let m = |f: fn(&crate::pipeline::StageTimes) -> f64| median(times.iter().map(f).collect());
        FlightSummary {
            source,
            env: sim.map(|s| s.world.env.to_string()),
            seed: sim.map(|s| s.world.seed),
            lighting: sim.map(|s| s.lighting.to_string()),
            planner: planner.into(),
            legs: end.legs,
            cycles: end.cycles,
            distance_m: sim.map(|s| s.distance_m),
            collided: end.collided,
            end: end.reason.clone(),
            decisions: judged.len(),
            successes: judged.iter().filter(|v| v.success).count(),
            failures_1: judged.iter().filter(|v| v.failure == Some(1)).count(),
            failures_2: judged.iter().filter(|v| v.failure == Some(2)).count(),
            translation_failures: count(Outcome::TranslationFailed),
            network_failures: count(Outcome::NetworkFailure),
            no_space: count(Outcome::NoSpace),
            timings_ms: crate::pipeline::StageTimes {
                rectify: m(|t| t.rectify),
                stereo: m(|t| t.stereo),
                normalise: m(|t| t.normalise),
                network: m(|t| t.network),
                decode: m(|t| t.decode),
                total: m(|t| t.total),
            },
            peak_rss_mb: crate::peak_rss_mb(),
        }
    }
}

/// The paper's Table 1 rows: outdoor / indoor in normal light, and abnormal light.
fn table_row(s: &FlightSummary) -> &'static str {
    let indoor = s
        .env
        .as_deref()
        .and_then(|e| e.parse::<deepfly_sim::Env>().ok())
        .is_some_and(|e| e.indoor());
    match (s.lighting.as_deref(), indoor) {
        (Some("normal") | None, false) => "Outdoors, normal light",
        (Some("normal") | None, true) => "Indoors, normal light",
        _ => "Abnormal light (indoors and outdoors)",
    }
}

/// `summary.md`: the flights, then Table 1's layout over all of them.
pub fn markdown(flights: &[FlightSummary]) -> String {
    let mut s = String::from(
        "# dfinfer fly: summary\n\n\
         Decisions are judged against the simulator's truth: a success is a leg that hits \
         nothing, or staying put where the same planner on the true disparity would not find \
         a clear leg either. Failure (1): translation or disparity (a failed move, or a wrong \
         decision that the true map would have got right); (2): the network or planner \
         (boxes out of order, or wrong even on the true map). Paper Table 1: 80 outdoor runs, \
         71 successful, 4 + 5 failures; 40 indoor, 34, 5 + 1; 20 abnormal light, 13, 5 + 2.\n\n\
         | flight | planner | legs | distance m | collision | decisions | success | (1) | (2) | cycle ms (median) | end |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for f in flights {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            f.source,
            f.planner,
            f.legs,
            f.distance_m.map_or("–".into(), |d| format!("{d:.1}")),
            if f.collided { "yes" } else { "no" },
            f.decisions,
            f.successes,
            f.failures_1,
            f.failures_2,
            if f.timings_ms.total.is_finite() {
                format!("{:.0}", f.timings_ms.total)
            } else {
                "–".into()
            },
            f.end
        );
    }
    s += "\n## Per environment and lighting\n\n| environment | lighting | planner | flights | legs | distance m | collisions | decisions | success | (1) | (2) |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    let mut groups: Vec<(String, String, &str)> = flights
        .iter()
        .map(|f| {
            (
                f.env.clone().unwrap_or_else(|| f.source.clone()),
                f.lighting.clone().unwrap_or_else(|| "–".into()),
                f.planner.as_str(),
            )
        })
        .collect();
    groups.dedup();
    groups.sort();
    groups.dedup();
    for (env, light, planner) in groups {
        let fs: Vec<_> = flights
            .iter()
            .filter(|f| {
                f.env.clone().unwrap_or_else(|| f.source.clone()) == env
                    && f.lighting.clone().unwrap_or_else(|| "–".into()) == light
                    && f.planner == planner
            })
            .collect();
        let sum = |g: fn(&FlightSummary) -> usize| fs.iter().map(|f| g(f)).sum::<usize>();
        let dist: f64 = fs.iter().filter_map(|f| f.distance_m).sum();
        s += &format!(
            "| {env} | {light} | {planner} | {} | {} | {dist:.1} | {} | {} | {} | {} | {} |\n",
            fs.len(),
            sum(|f| f.legs),
            sum(|f| f.collided as usize),
            sum(|f| f.decisions),
            sum(|f| f.successes),
            sum(|f| f.failures_1),
            sum(|f| f.failures_2)
        );
    }
    s += "\n## Table 1 layout\n\n| environment | planner | decisions | successful | failure (1) | failure (2) | collisions |\n|---|---|---|---|---|---|---|\n";
    let mut keys: Vec<(&str, &str)> = flights
        .iter()
        .map(|f| (table_row(f), f.planner.as_str()))
        .collect();
    keys.sort();
    keys.dedup();
    for (row, planner) in keys {
        let fs: Vec<_> = flights
            .iter()
            .filter(|f| table_row(f) == row && f.planner == planner)
            .collect();
        let sum = |g: fn(&FlightSummary) -> usize| fs.iter().map(|f| g(f)).sum::<usize>();
        s += &format!(
            "| {row} | {planner} | {} | {} | {} | {} | {} |\n",
            sum(|f| f.decisions),
            sum(|f| f.successes),
            sum(|f| f.failures_1),
            sum(|f| f.failures_2),
            sum(|f| f.collided as usize)
        );
    }
    s
}

/// The top-down view of a simulated flight: the solids' footprints (dark where they reach the
/// flight's altitudes), the path, the legs' ends (waypoints reached), turns, the landing and
/// any collision.
pub fn trajectory_png(sim: &Sim, title: &str, out: &Path) -> Result<()> {
    write_png(out, trajectory(sim, title)?.into())
}

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The embedded font is valid; a failure would only lose the labels.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

fn plot_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the trajectory: {e}")
}

pub fn trajectory(sim: &Sim, title: &str) -> Result<image::RgbImage> {
    use deepfly_sim::geom::Shape;
    register_font();
    let pts: Vec<PathPoint> = sim.path.clone();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let (mut z0, mut z1) = (f64::MAX, f64::MIN);
    for p in &pts {
        x0 = x0.min(p.position[0]);
        x1 = x1.max(p.position[0]);
        y0 = y0.min(p.position[1]);
        y1 = y1.max(p.position[1]);
        if p.kind != "land" {
            z0 = z0.min(p.position[2]);
            z1 = z1.max(p.position[2]);
        }
    }
    // Room around the path, at least 16 m a side; the same scale on both axes.
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let half = ((x1 - x0).max(y1 - y0) / 2.0 + 5.0).max(8.0);
    let (x0, x1, y0, y1) = (cx - half, cx + half, cy - half, cy + half);
    let side = 900u32;
    let mut buf = vec![255u8; (side * side * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (side, side)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(44)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("east (m)")
            .y_desc("north (m)")
            .light_line_style(TRANSPARENT)
            .draw()
            .map_err(plot_err)?;
        let at_height = RGBColor(90, 90, 90);
        let below = RGBColor(200, 200, 200);
        let band = (z0 - 0.3, z1 + 0.3);
        let colour = |lo: f32, hi: f32| {
            if (lo as f64) <= band.1 && (hi as f64) >= band.0 {
                at_height
            } else {
                below
            }
        };
        let inside = |bx0: f32, by0: f32, bx1: f32, by1: f32| {
            (bx1 as f64) >= x0 && (bx0 as f64) <= x1 && (by1 as f64) >= y0 && (by0 as f64) <= y1
        };
        // A footprint disc (trunk, pole, pillar, crown) when it is in view.
        let disc = |chart: &mut ChartContext<
            '_,
            BitMapBackend<'_>,
            Cartesian2d<
                plotters::coord::types::RangedCoordf64,
                plotters::coord::types::RangedCoordf64,
            >,
        >,
                    c: [f32; 2],
                    r: f32,
                    colour: RGBColor|
         -> Result<()> {
            if !inside(c[0] - r, c[1] - r, c[0] + r, c[1] + r) {
                return Ok(());
            }
            let pts: Vec<(f64, f64)> = (0..24)
                .map(|i| {
                    let a = i as f64 / 24.0 * std::f64::consts::TAU;
                    (
                        c[0] as f64 + r as f64 * a.cos(),
                        c[1] as f64 + r as f64 * a.sin(),
                    )
                })
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(pts, colour.filled())))
                .map_err(plot_err)?;
            Ok(())
        };
        for o in &sim.world.objects {
            match o.shape {
                Shape::Cuboid { min, max } => {
                    if inside(min[0], min[1], max[0], max[1]) {
                        chart
                            .draw_series(std::iter::once(Rectangle::new(
                                [
                                    (min[0] as f64, min[1] as f64),
                                    (max[0] as f64, max[1] as f64),
                                ],
                                colour(min[2], max[2]).filled(),
                            )))
                            .map_err(plot_err)?;
                    }
                }
                Shape::Cylinder {
                    centre,
                    radius,
                    z0,
                    z1,
                } => disc(&mut chart, centre, radius, colour(z0, z1))?,
                Shape::Sphere { centre, radius } => disc(
                    &mut chart,
                    [centre[0], centre[1]],
                    radius,
                    colour(centre[2] - radius, centre[2] + radius),
                )?,
            }
        }
        let path = RGBColor(31, 119, 180);
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.position[0], p.position[1])),
                path.stroke_width(3),
            ))
            .map_err(plot_err)?
            .label("path")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], path.stroke_width(3))
            });
        for p in &pts {
            let xy = (p.position[0], p.position[1]);
            match p.kind {
                "start" => {
                    chart
                        .draw_series(std::iter::once(Circle::new(xy, 7, GREEN.filled())))
                        .map_err(plot_err)?;
                }
                "leg" => {
                    chart
                        .draw_series(std::iter::once(Circle::new(
                            xy,
                            5,
                            RGBColor(255, 165, 0).filled(),
                        )))
                        .map_err(plot_err)?;
                }
                "turn" => {
                    chart
                        .draw_series(std::iter::once(Circle::new(xy, 8, path.stroke_width(2))))
                        .map_err(plot_err)?;
                }
                "land" => {
                    chart
                        .draw_series(std::iter::once(TriangleMarker::new(xy, 8, BLACK.filled())))
                        .map_err(plot_err)?;
                }
                "collision" => {
                    chart
                        .draw_series(std::iter::once(Cross::new(xy, 10, RED.stroke_width(4))))
                        .map_err(plot_err)?;
                }
                _ => {}
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    image::RgbImage::from_raw(side, side, buf).context("plot buffer has the wrong size")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
    }
}
