//! `curves.png` of a run: the training and validation curves of metrics.csv, redrawn at
//! every checkpoint (and by `dftrain plot RUN`).

use anyhow::{Context, Result, bail};
use deepfly_core::atomic::write_atomic;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// Size of curves.png.
pub const SIZE: (u32, u32) = (1200, 800);

/// Colours of the curves (tests look for them).
pub const TRAIN: RGBColor = RGBColor(31, 119, 180);
pub const VAL: RGBColor = RGBColor(214, 39, 40);
const METRIC_COLOURS: [RGBColor; 4] = [
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(127, 127, 127),
];

/// One row of metrics.csv; validation columns are empty on rows without a validation pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub iteration: f64,
    pub lr: f64,
    pub loss: f64,
    /// val_loss, count accuracy, slot IoU, order-failure rate, waypoint success.
    pub val: Option<[f64; 5]>,
}

/// Parses metrics.csv (header names, not positions, pick the columns).
pub fn parse(text: &str) -> Result<Vec<Row>> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .context("metrics.csv is empty")?
        .split(',')
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("metrics.csv has no column {name:?}"))
    };
    let (it, lr, loss) = (col("iteration")?, col("lr")?, col("loss")?);
    let val_cols = [
        col("val_loss")?,
        col("val_count_accuracy")?,
        col("val_slot_iou")?,
        col("val_order_failure_rate")?,
        col("val_waypoint_success")?,
    ];
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| -> Result<f64> {
            let v = f.get(i).copied().unwrap_or("");
            v.parse()
                .with_context(|| format!("metrics.csv line {}: {v:?} is not a number", n + 2))
        };
        let val = if f.get(val_cols[0]).is_some_and(|v| !v.is_empty()) {
            let mut v = [0.0; 5];
            for (k, &c) in val_cols.iter().enumerate() {
                v[k] = num(c)?;
            }
            Some(v)
        } else {
            None
        };
        rows.push(Row {
            iteration: num(it)?,
            lr: num(lr)?,
            loss: num(loss)?,
            val,
        });
    }
    Ok(rows)
}

/// Draws `rows` as an RGB image of [`SIZE`]: loss (log scale, training and validation) on
/// top, the learning rate (log scale, the phases of §4.3) and the validation metrics below.
pub fn draw(rows: &[Row], title: &str) -> Result<image::RgbImage> {
    if rows.is_empty() {
        bail!("no metrics to plot yet");
    }
    register_font();
    let (w, h) = SIZE;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let root = root.titled(title, ("sans-serif", 22)).map_err(plot_err)?;
        let (top, bottom) = root.split_vertically(h * 55 / 100);
        let (left, right) = bottom.split_horizontally(w / 2);
        loss_panel(&top, rows)?;
        lr_panel(&left, rows)?;
        metric_panel(&right, rows)?;
        root.present().map_err(plot_err)?;
    }
    image::RgbImage::from_raw(w, h, buf).context("plot buffer has the wrong size")
}

/// Reads `run/metrics.csv` and writes `run/curves.png` (atomically).
pub fn plot_run(run: &Path) -> Result<std::path::PathBuf> {
    let csv = run.join("metrics.csv");
    let text =
        std::fs::read_to_string(&csv).with_context(|| format!("reading {}", csv.display()))?;
    let rows = parse(&text).with_context(|| format!("reading {}", csv.display()))?;
    let name = run
        .file_name()
        .map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into());
    let img = draw(&rows, &name)?;
    let out = run.join("curves.png");
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding curves.png")?;
    write_atomic(&out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    Ok(out)
}

fn plot_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the curves: {e}")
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

fn x_range(rows: &[Row]) -> std::ops::Range<f64> {
    let lo = rows.first().map_or(0.0, |r| r.iteration).min(0.0);
    let hi = rows.iter().map(|r| r.iteration).fold(1.0, f64::max);
    lo..hi
}

/// A positive range around `values` for a log axis, padded by a factor of 1.5 each side.
fn log_range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return 0.1..1.0;
    }
    lo / 1.5..hi * 1.5
}

fn loss_panel(area: &DrawingArea<BitMapBackend, Shift>, rows: &[Row]) -> Result<()> {
    let y = log_range(
        rows.iter()
            .map(|r| r.loss)
            .chain(rows.iter().filter_map(|r| r.val.map(|v| v[0]))),
    );
    let floor = y.start;
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .caption("loss (Euclidean, §4.3)", ("sans-serif", 18))
        .build_cartesian_2d(x_range(rows), y.log_scale())
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_desc("loss")
        .y_labels(12)
        .y_label_formatter(&|v| format!("{v:.3}"))
        .draw()
        .map_err(plot_err)?;
    let pos = |v: f64| if v > 0.0 { v } else { floor };
    chart
        .draw_series(LineSeries::new(
            rows.iter().map(|r| (r.iteration, pos(r.loss))),
            TRAIN.stroke_width(2),
        ))
        .map_err(plot_err)?
        .label("training (mean since the last row)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], TRAIN.stroke_width(2)));
    let val: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| r.val.map(|v| (r.iteration, pos(v[0]))))
        .collect();
    if !val.is_empty() {
        chart
            .draw_series(LineSeries::new(val.iter().copied(), VAL.stroke_width(2)))
            .map_err(plot_err)?
            .label("validation")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], VAL.stroke_width(2)));
        chart
            .draw_series(val.iter().map(|&p| Circle::new(p, 3, VAL.filled())))
            .map_err(plot_err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

fn lr_panel(area: &DrawingArea<BitMapBackend, Shift>, rows: &[Row]) -> Result<()> {
    let steps: Vec<&Row> = rows.iter().filter(|r| r.lr > 0.0).collect();
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .caption("learning rate (phases)", ("sans-serif", 18))
        .build_cartesian_2d(
            x_range(rows),
            log_range(rows.iter().map(|r| r.lr)).log_scale(),
        )
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_labels(4)
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(plot_err)?;
    chart
        .draw_series(LineSeries::new(
            // A step: a row's rate is that of the iterations since the previous row.
            std::iter::once(0.0)
                .chain(steps.iter().map(|r| r.iteration))
                .zip(steps.iter())
                .flat_map(|(from, r)| [(from, r.lr), (r.iteration, r.lr)]),
            BLACK.stroke_width(2),
        ))
        .map_err(plot_err)?;
    Ok(())
}

fn metric_panel(area: &DrawingArea<BitMapBackend, Shift>, rows: &[Row]) -> Result<()> {
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .caption("validation metrics", ("sans-serif", 18))
        .build_cartesian_2d(x_range(rows), 0.0..1.0)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .draw()
        .map_err(plot_err)?;
    let names = [
        "count accuracy",
        "slot IoU",
        "order failures",
        "waypoint success",
    ];
    for (k, name) in names.iter().enumerate() {
        let colour = METRIC_COLOURS[k];
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| r.val.map(|v| (r.iteration, v[k + 1].clamp(0.0, 1.0))))
            .collect();
        if pts.is_empty() {
            continue;
        }
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
            .map_err(plot_err)?
            .label(*name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    if rows.iter().any(|r| r.val.is_some()) {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean row of a colour's pixels in the loss panel (top 55 %) with x in `cols`.
    fn mean_row(img: &image::RgbImage, c: RGBColor, cols: std::ops::Range<u32>) -> f64 {
        let (mut sum, mut n) = (0.0, 0.0);
        for y in 0..img.height() * 55 / 100 {
            for x in cols.clone() {
                if img.get_pixel(x, y).0 == [c.0, c.1, c.2] {
                    sum += y as f64;
                    n += 1.0;
                }
            }
        }
        assert!(n > 0.0, "no pixels of {c:?} in columns {cols:?}");
        sum / n
    }

    fn csv(n: usize) -> String {
        let mut s = String::from(
            "iteration,phase,lr,loss,images_per_s,val_loss,val_count_accuracy,val_slot_iou,val_order_failure_rate,val_waypoint_success\n",
        );
        for i in 1..=n {
            // Loss falling from 10 to 0.1 (log-linear), validation every 10th row.
            let loss = 10f64 * 0.01f64.powf(i as f64 / n as f64);
            let v = if i % 10 == 0 {
                format!("{},0.5,0.4,0.1,0.6", loss * 1.2)
            } else {
                ",,,,".into()
            };
            s.push_str(&format!("{i},0,1e-2,{loss},10.0,{v}\n"));
        }
        s
    }

    #[test]
    fn parses_rows_with_and_without_validation() {
        let rows = parse(&csv(20)).unwrap();
        assert_eq!(rows.len(), 20);
        assert_eq!(rows[0].val, None);
        assert_eq!(rows[9].iteration, 10.0);
        assert_eq!(rows[9].lr, 0.01);
        let v = rows[9].val.unwrap();
        assert!((v[0] - 1.2 * 10.0 * 0.01f64.powf(0.5)).abs() < 1e-9);
        assert_eq!(&v[1..], &[0.5, 0.4, 0.1, 0.6]);
        let err = parse("iteration,lr,loss\n1,1e-3,0.5\n").unwrap_err();
        assert!(format!("{err:#}").contains("val_loss"), "{err:#}");
        let mut bad = csv(2);
        bad.push_str("3,0,1e-2,oops,1,,,,,\n");
        let err = parse(&bad).unwrap_err();
        assert!(format!("{err:#}").contains("line 4"), "{err:#}");
    }

    /// A falling loss is drawn falling: the training curve's pixels sit higher (smaller row)
    /// on the left of the loss panel than on its right, and the validation curve is drawn.
    #[test]
    fn falling_loss_is_drawn_falling() {
        let img = draw(&parse(&csv(200)).unwrap(), "test").unwrap();
        assert_eq!(img.dimensions(), SIZE);
        let left = mean_row(&img, TRAIN, 100..300);
        let right = mean_row(&img, TRAIN, 900..1150);
        // Log-linear fall across two decades spans most of the panel's ~330 px height.
        assert!(right - left > 150.0, "left {left} right {right}");
        let _ = mean_row(&img, VAL, 300..1100);
        // Labels are drawn: dark text pixels exist in the title band.
        let dark = (0..30)
            .flat_map(|y| (0..SIZE.0).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 100))
            .count();
        assert!(dark > 20, "no title text drawn ({dark} dark pixels)");
    }

    #[test]
    fn nothing_to_plot_is_an_error() {
        assert!(draw(&[], "x").is_err());
        assert!(parse("").is_err());
    }
}
