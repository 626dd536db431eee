//! `platoon bag plot`: the paper's figures from recorded runs, as PNG and SVG. Per bag:
//! desired and actual position and speed of every follower (Fig. 6), their errors over
//! time, and for a learning run the residual and the learner's losses (Figs. 9-12); for
//! several bags one figure comparing them.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::bag_eval::RecordedRun;

const SIZE: (u32, u32) = (1200, 800);

/// A named polyline.
struct Series {
    label: String,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    dashed: bool,
}

/// One chart of a figure.
struct Panel {
    title: String,
    x_label: &'static str,
    y_label: &'static str,
    series: Vec<Series>,
}

fn color(i: usize) -> RGBColor {
    const COLORS: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    COLORS[i % COLORS.len()]
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let points = || panel.series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = bounds(points().map(|p| p.0));
    let (y0, y1) = bounds(points().map(|p| p.1));
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart.configure_mesh().x_desc(panel.x_label).y_desc(panel.y_label).label_style(("sans-serif", 16)).axis_desc_style(("sans-serif", 18)).draw()?;
    for s in &panel.series {
        let finite: Vec<(f64, f64)> = s.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        let style = s.color.stroke_width(2);
        let legend_color = s.color;
        let drawn =
            if s.dashed { chart.draw_series(DashedLineSeries::new(finite, 8, 6, style))? } else { chart.draw_series(LineSeries::new(finite, style))? };
        drawn.label(&s.label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], legend_color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel]) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, panel) in areas.iter().zip(panels) {
        draw_panel(area, panel)?;
    }
    root.present()?;
    Ok(())
}

/// Writes `dir/name.png` and `dir/name.svg`.
fn write_figure(dir: &Path, name: &str, panels: &[Panel]) -> anyhow::Result<Vec<PathBuf>> {
    register_font();
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    let h = SIZE.1 / 2 * panels.len() as u32;
    draw_figure(BitMapBackend::new(&png, (SIZE.0, h)).into_drawing_area(), panels).with_context(|| format!("cannot draw {}", png.display()))?;
    draw_figure(SVGBackend::new(&svg, (SIZE.0, h)).into_drawing_area(), panels).with_context(|| format!("cannot draw {}", svg.display()))?;
    Ok(vec![png, svg])
}

/// The PNG text needs a font, and the machine may have none installed: DejaVu Sans is
/// compiled in.
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular()).ok();
    });
}

/// Per follower over time [s]: (desired, actual) of what `pick` selects.
fn per_vehicle(run: &RecordedRun, pick: impl Fn(&platoon_msgs::VehicleState) -> f64, reference: impl Fn(usize, usize) -> f64) -> Tracked {
    let dt = run.scenario.dt_s;
    (0..run.scenario.followers.len())
        .map(|i| {
            let actual = run.record.states.iter().filter_map(|s| s.vehicles.get(i).map(|v| (s.step as f64 * dt, pick(v)))).collect();
            let desired = run.record.states.iter().map(|s| (s.step as f64 * dt, reference(i, s.step as usize))).collect();
            (desired, actual)
        })
        .collect()
}

/// Per follower, desired and actual (time [s], value).
type Tracked = Vec<(Vec<(f64, f64)>, Vec<(f64, f64)>)>;

/// One quantity of every follower, desired and actual, with its axis labels.
struct Quantity {
    name: &'static str,
    value_label: &'static str,
    error_label: &'static str,
    data: Tracked,
}

/// Position and speed: what Fig. 6 and the error figure both draw.
fn position_and_speed(run: &RecordedRun) -> [Quantity; 2] {
    let f = &run.scenario.followers;
    [
        Quantity {
            name: "position",
            value_label: "position [m]",
            error_label: "position error [m]",
            data: per_vehicle(run, |v| v.position_m, |i, k| f[i].position_m[k]),
        },
        Quantity {
            name: "speed",
            value_label: "speed [m/s]",
            error_label: "speed error [m/s]",
            data: per_vehicle(run, |v| v.speed_mps, |i, k| f[i].speed_mps[k]),
        },
    ]
}

fn trajectories(run: &RecordedRun, name: &str) -> Vec<Panel> {
    position_and_speed(run)
        .into_iter()
        .map(|q| Panel {
            title: format!("{name}: {}, desired (dashed) and actual", q.name),
            x_label: "time [s]",
            y_label: q.value_label,
            series: q
                .data
                .into_iter()
                .enumerate()
                .flat_map(|(i, (desired, actual))| {
                    [
                        Series { label: format!("vehicle {} desired", i + 1), points: desired, color: color(i), dashed: true },
                        Series { label: format!("vehicle {} actual", i + 1), points: actual, color: color(i), dashed: false },
                    ]
                })
                .collect(),
        })
        .collect()
}

fn errors(run: &RecordedRun, name: &str) -> Vec<Panel> {
    position_and_speed(run)
        .into_iter()
        .map(|q| Panel {
            title: format!("{name}: {} error, actual - desired", q.name),
            x_label: "time [s]",
            y_label: q.error_label,
            series: q
                .data
                .into_iter()
                .enumerate()
                .map(|(i, (desired, actual))| Series {
                    label: format!("vehicle {}", i + 1),
                    points: actual.iter().zip(&desired).map(|(a, d)| (a.0, a.1 - d.1)).collect(),
                    color: color(i),
                    dashed: false,
                })
                .collect(),
        })
        .collect()
}

fn learner(run: &RecordedRun, name: &str) -> Vec<Panel> {
    let dt = run.scenario.dt_s;
    let vehicles = run.scenario.followers.len();
    let residual = Panel {
        title: format!("{name}: learned residual added to the physics command"),
        x_label: "time [s]",
        y_label: "residual [m/s]",
        series: (0..vehicles)
            .map(|i| Series {
                label: format!("vehicle {}", i + 1),
                points: run.residual_by_step.iter().filter_map(|(k, r)| r.get(i).map(|x| (*k as f64 * dt, *x))).collect(),
                color: color(i),
                dashed: false,
            })
            .collect(),
    };
    let trained: Vec<&platoon_msgs::LearnerStatus> = run.record.retrains.iter().filter(|r| r.epochs > 0).collect();
    let loss = |label: &str, i: usize, pick: fn(&platoon_msgs::LearnerStatus) -> f64| Series {
        label: label.to_owned(),
        points: trained.iter().map(|r| (r.step as f64 * dt, pick(r))).collect(),
        color: color(i),
        dashed: false,
    };
    let losses = Panel {
        title: format!("{name}: learner losses at each retrain"),
        x_label: "time [s]",
        y_label: "loss (MSE) [(m/s)^2]",
        series: vec![loss("training", 0, |r| r.train_loss), loss("validation", 1, |r| r.validation_loss)],
    };
    vec![residual, losses]
}

fn comparison(runs: &[(String, RecordedRun)]) -> Vec<Panel> {
    let panel = |title: &str, y_label: &'static str, position: bool| Panel {
        title: format!("mean absolute {title} error over the followers"),
        x_label: "time [s]",
        y_label,
        series: runs
            .iter()
            .enumerate()
            .map(|(j, (name, run))| Series {
                label: name.clone(),
                points: run
                    .record
                    .states
                    .iter()
                    .map(|s| {
                        let k = s.step as usize;
                        let e: f64 = s
                            .vehicles
                            .iter()
                            .zip(&run.scenario.followers)
                            .map(|(v, r)| if position { v.position_m - r.position_m[k] } else { v.speed_mps - r.speed_mps[k] }.abs())
                            .sum();
                        (k as f64 * run.scenario.dt_s, e / s.vehicles.len().max(1) as f64)
                    })
                    .collect(),
                color: color(j),
                dashed: false,
            })
            .collect(),
    };
    vec![panel("position", "|position error| [m]", true), panel("speed", "|speed error| [m/s]", false)]
}

/// Draws the figures of `runs` (name, run) into `dir`; returns the files written.
pub fn plot(runs: &[(String, RecordedRun)], dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut files = Vec::new();
    for (name, run) in runs {
        files.extend(write_figure(dir, &format!("{name}_trajectories"), &trajectories(run, name))?);
        files.extend(write_figure(dir, &format!("{name}_errors"), &errors(run, name))?);
        if !run.residual_by_step.is_empty() {
            files.extend(write_figure(dir, &format!("{name}_learner"), &learner(run, name))?);
        }
    }
    if runs.len() > 1 {
        files.extend(write_figure(dir, "comparison", &comparison(runs))?);
    }
    Ok(files)
}
