//! `platoon bag plot`: the paper's figures from recorded runs, as PNG and SVG. Per bag:
//! desired and actual gap to the vehicle ahead and speed of every follower (Fig. 6, with
//! the gap in place of the positions, which lie on top of each other at this scale), their
//! position and speed errors over time, the leader's speed over each follower's spacing
//! error (as the string-stability literature draws a manoeuvre), and for a learning run the residual and the
//! learner's losses (Figs. 9-12); for several bags one figure comparing them. Figures are
//! titled with what the bag says was run (controller and scenario). Each panel
//! has its legend beside the data, lines are clipped to the panel's axes, and tick labels
//! carry only the decimals their spacing needs.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::bag_eval::RecordedRun;
use crate::controllers::Controller;
use crate::string_stability::{FrequencyGains, Sweep};

const SIZE: (u32, u32) = (1200, 800);
/// Width of the legend beside each panel [px].
const LEGEND_W: u32 = 230;
/// Dash and gap of a dashed line [px].
const DASH: (u32, u32) = (8, 6);

/// A named polyline.
struct Series {
    label: String,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    dashed: bool,
    /// A circle at each point (a measurement).
    markers: bool,
}

/// One chart of a figure.
struct Panel {
    title: String,
    x_label: &'static str,
    y_label: &'static str,
    series: Vec<Series>,
    /// The x values are log10 of what the ticks show.
    log_x: bool,
}

/// The colour of line `i`: twenty distinct ones, the ten of matplotlib's `tab10` and then
/// their light shades, so that neighbours in a platoon never share or resemble one.
fn color(i: usize) -> RGBColor {
    const COLORS: [RGBColor; 20] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
        RGBColor(174, 199, 232),
        RGBColor(255, 187, 120),
        RGBColor(152, 223, 138),
        RGBColor(255, 152, 150),
        RGBColor(197, 176, 213),
        RGBColor(196, 156, 148),
        RGBColor(247, 182, 210),
        RGBColor(199, 199, 199),
        RGBColor(219, 219, 141),
        RGBColor(158, 218, 229),
    ];
    COLORS[i % COLORS.len()]
}

/// Where a legend of `entries` goes in a panel `height_px` high, beside the data: the
/// left end of each entry's line [px from the legend's corner], the font size and the
/// column width [px]. One column of 24 px rows while they fit, then columns of denser rows
/// side by side.
fn legend_layout(entries: usize, height_px: u32) -> (Vec<(i32, i32)>, u32, usize) {
    let usable = height_px.saturating_sub(60) as usize;
    let (row, font, columns) = if entries * 24 <= usable {
        (24, 15, 1)
    } else {
        let per_column = (usable / 16).max(1);
        (16, 12, entries.div_ceil(per_column))
    };
    let rows = entries.div_ceil(columns).max(1);
    let width = LEGEND_W as usize / columns;
    let at = (0..entries).map(|j| ((8 + width * (j / rows)) as i32, (48 + row * (j % rows)) as i32)).collect();
    (at, font, width)
}

/// `label` cut to what `width_px` holds in a `font` px font (about 0.6 em a character),
/// an ellipsis where it was cut.
fn fitted(label: &str, width_px: usize, font: u32) -> String {
    let fits = (width_px as f64 / (0.6 * f64::from(font))) as usize;
    if label.chars().count() <= fits {
        label.to_owned()
    } else {
        label.chars().take(fits.saturating_sub(1)).chain(['…']).collect()
    }
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

/// A tick label: at most the decimals a spacing of `step` needs (the ticks are at least that
/// far apart), trailing zeros dropped, and no `-0`.
fn tick(v: f64, step: f64) -> String {
    let decimals = if step > 0.0 && step.is_finite() { (-step.log10().floor()).max(0.0) as usize } else { 0 };
    let text = format!("{v:.decimals$}");
    let text = if text.contains('.') { text.trim_end_matches('0').trim_end_matches('.').to_owned() } else { text };
    if text == "-0" {
        "0".to_owned()
    } else {
        text
    }
}

/// The values 1, 2 and 5 times a power of ten between `10^lo` and `10^hi`.
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let decades = lo.floor() as i32..=hi.ceil() as i32;
    decades.flat_map(|d| [1.0, 2.0, 5.0].map(|m| m * 10f64.powi(d))).filter(|v| (lo..=hi).contains(&v.log10())).collect()
}

/// The parts of the polyline `points` inside `[x0, x1] x [y0, y1]`, each segment cut where
/// it leaves the box (Liang-Barsky), so that nothing is drawn over the axes or another panel.
fn clipped(points: &[(f64, f64)], (x0, x1): (f64, f64), (y0, y1): (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for pair in points.windows(2) {
        let ((ax, ay), (bx, by)) = (pair[0], pair[1]);
        if ![ax, ay, bx, by].iter().all(|v| v.is_finite()) {
            open = false;
            continue;
        }
        let (dx, dy) = (bx - ax, by - ay);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        let inside = [(-dx, ax - x0), (dx, x1 - ax), (-dy, ay - y0), (dy, y1 - ay)].iter().all(|&(p, q)| {
            if p == 0.0 {
                return q >= 0.0;
            }
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            t0 <= t1
        });
        if !inside {
            open = false;
            continue;
        }
        let (start, end) = ((ax + t0 * dx, ay + t0 * dy), (ax + t1 * dx, ay + t1 * dy));
        match runs.last_mut() {
            Some(run) if open && t0 == 0.0 => run.push(end),
            _ => runs.push(vec![start, end]),
        }
        open = t1 == 1.0;
    }
    runs
}

/// The legend's entries: each label once, in its colour; where a panel mixes dashed and
/// solid lines, a grey key of each style: desired (dashed) and actual (solid).
fn legend_entries(panel: &Panel) -> Vec<(String, RGBColor, bool)> {
    let mut entries: Vec<(String, RGBColor, bool)> = Vec::new();
    for s in &panel.series {
        if !entries.iter().any(|(label, _, _)| *label == s.label) {
            entries.push((s.label.clone(), s.color, false));
        }
    }
    if panel.series.iter().any(|s| s.dashed) && panel.series.iter().any(|s| !s.dashed) {
        let grey = RGBColor(90, 90, 90);
        entries.extend([("desired".to_owned(), grey, true), ("actual".to_owned(), grey, false)]);
    }
    entries
}

/// A horizontal line from `x0` to `x1` at `y`, dashed or solid.
fn legend_line<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, (x0, x1, y): (i32, i32, i32), color: RGBColor, dashed: bool) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let style = color.stroke_width(2);
    if dashed {
        let mut x = x0;
        while x < x1 {
            area.draw(&PathElement::new(vec![(x, y), ((x + DASH.0 as i32).min(x1), y)], style))?;
            x += (DASH.0 + DASH.1) as i32;
        }
    } else {
        area.draw(&PathElement::new(vec![(x0, y), (x1, y)], style))?;
    }
    Ok(())
}

/// How the lines of a figure are stroked.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Strokes {
    /// Each line one polyline (SVG: the viewer joins its segments).
    Polylines,
    /// Each segment on its own (PNG: plotters fills a thick polyline as one polygon, whose
    /// inner corners shoot far out of the line where it turns sharply, as a chattering
    /// speed does, and mark the figure outside the axes).
    Segments,
}

/// Draws `panel` into `area`; the pixel columns and rows of its axes' box.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    strokes: Strokes,
) -> anyhow::Result<(std::ops::Range<i32>, std::ops::Range<i32>)>
where
    DB::ErrorType: 'static,
{
    let (data_area, legend_area) = area.split_horizontally(area.dim_in_pixel().0.saturating_sub(LEGEND_W));
    let points = || panel.series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = bounds(points().map(|p| p.0));
    let (y0, y1) = bounds(points().map(|p| p.1));
    // A long title in a smaller font, so that it fits above the axes.
    let caption_px = (22 * 80 / panel.title.chars().count().max(80)).max(11) as u32;
    let mut chart = ChartBuilder::on(&data_area)
        .caption(&panel.title, ("sans-serif", caption_px))
        .margin(12)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    // About ten ticks per axis: their spacing sets the decimals shown.
    let (x_step, y_step) = ((x1 - x0) / 10.0, (y1 - y0) / 10.0);
    // A log axis has its ticks at 1, 2 and 5 of each decade, drawn here: the mesh's own
    // are evenly spaced in log10, at values such as 0.0251.
    chart
        .configure_mesh()
        .x_desc(panel.x_label)
        .y_desc(panel.y_label)
        .x_labels(if panel.log_x { 0 } else { 10 })
        .x_label_formatter(&|v| tick(*v, x_step))
        .y_label_formatter(&|v| tick(*v, y_step))
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    if panel.log_x {
        for v in log_ticks(x0, x1) {
            let x = v.log10();
            chart.draw_series(std::iter::once(PathElement::new(vec![(x, y0), (x, y1)], RGBColor(220, 220, 220).stroke_width(1))))?;
            // The chart's pixels are the figure's; the text goes into this panel's area.
            let ((px, py), (bx, by)) = (chart.backend_coord(&(x, y0)), data_area.get_base_pixel());
            let label = tick(v, v / 10.0);
            data_area.draw(&Text::new(label.clone(), (px - bx - 4 * label.len() as i32, py - by + 8), ("sans-serif", 16)))?;
        }
    }
    for s in &panel.series {
        let style = s.color.stroke_width(2);
        for run in clipped(&s.points, (x0, x1), (y0, y1)) {
            match (s.dashed, strokes) {
                (true, _) => chart.draw_series(DashedLineSeries::new(run, DASH.0, DASH.1, style))?,
                (false, Strokes::Polylines) => chart.draw_series(LineSeries::new(run, style))?,
                (false, Strokes::Segments) => chart.draw_series(run.windows(2).map(|w| PathElement::new(w.to_vec(), style)))?,
            };
        }
        if s.markers {
            let inside = s.points.iter().filter(|(x, y)| (x0..=x1).contains(x) && (y0..=y1).contains(y));
            chart.draw_series(inside.map(|&p| Circle::new(p, 4, s.color.stroke_width(2))))?;
        }
    }
    let entries = legend_entries(panel);
    let (at, font, width) = legend_layout(entries.len(), legend_area.dim_in_pixel().1);
    let line_px = 2 * font as i32 + 2;
    let text_px = width.saturating_sub(line_px as usize + 16);
    for ((label, color, dashed), (x, y)) in entries.into_iter().zip(at) {
        legend_line(&legend_area, (x, x + line_px, y), color, dashed)?;
        legend_area.draw(&Text::new(fitted(&label, text_px, font), (x + line_px + 8, y - font as i32 * 3 / 5), ("sans-serif", font)))?;
    }
    Ok(chart.plotting_area().get_pixel_range())
}

fn draw_figure<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel], strokes: Strokes) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, panel) in areas.iter().zip(panels) {
        draw_panel(area, panel, strokes)?;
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
    draw_figure(BitMapBackend::new(&png, (SIZE.0, h)).into_drawing_area(), panels, Strokes::Segments)
        .with_context(|| format!("cannot draw {}", png.display()))?;
    draw_figure(SVGBackend::new(&svg, (SIZE.0, h)).into_drawing_area(), panels, Strokes::Polylines)
        .with_context(|| format!("cannot draw {}", svg.display()))?;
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

/// Per follower over time [s]: (desired, actual) gap to the vehicle ahead, the leader on
/// its reference (on a ring, the last follower a lap on).
fn gaps(run: &RecordedRun) -> Tracked {
    let s = &run.scenario;
    // Per state, its time and the gaps of the positions `of` it gives.
    let rows = |of: &dyn Fn(&platoon_msgs::PlatoonState) -> Vec<f64>| -> Vec<(f64, Vec<f64>)> {
        let gaps = |state: &platoon_msgs::PlatoonState| {
            let k = state.step as usize;
            (k as f64 * s.dt_s, platoon_plant::metrics::gaps_m(&s.road, s.leader.position_m[k], &of(state)).collect())
        };
        run.record.states.iter().map(gaps).collect()
    };
    let actual = rows(&|state| state.vehicles.iter().map(|v| v.position_m).collect());
    let desired = rows(&|state| s.followers.iter().map(|f| f.position_m[state.step as usize]).collect());
    let of = |rows: &[(f64, Vec<f64>)], i: usize| rows.iter().filter_map(|(t, g)| g.get(i).map(|g| (*t, *g))).collect();
    (0..s.followers.len()).map(|i| (of(&desired, i), of(&actual, i))).collect()
}

fn trajectories(run: &RecordedRun, name: &str) -> Vec<Panel> {
    let [_, speed] = position_and_speed(run);
    [("gap to the vehicle ahead", "gap [m]", gaps(run)), ("speed", speed.value_label, speed.data)]
        .into_iter()
        .map(|(what, y_label, data)| Panel {
            title: format!("{name}: {what}, desired and actual"),
            x_label: "time [s]",
            y_label,
            series: data
                .into_iter()
                .enumerate()
                .flat_map(|(i, (desired, actual))| {
                    [
                        Series { label: format!("vehicle {}", i + 1), points: desired, color: color(i), dashed: true, markers: false },
                        Series { label: format!("vehicle {}", i + 1), points: actual, color: color(i), dashed: false, markers: false },
                    ]
                })
                .collect(),
            log_x: false,
        })
        .collect()
}

/// The string-stability view: the leader's speed, and each follower's spacing error (its
/// gap less the reference's gap), which grows along a string-unstable platoon.
fn spacing(run: &RecordedRun, name: &str) -> Vec<Panel> {
    let s = &run.scenario;
    let leader = run.record.states.iter().map(|state| (state.step as f64 * s.dt_s, s.leader.speed_mps[state.step as usize])).collect();
    let errors = gaps(run)
        .into_iter()
        .enumerate()
        .map(|(i, (desired, actual))| Series {
            label: format!("vehicle {}", i + 1),
            points: actual.iter().zip(&desired).map(|(&(t, a), &(_, d))| (t, a - d)).collect(),
            color: color(i),
            dashed: false,
            markers: false,
        })
        .collect();
    vec![
        Panel {
            title: format!("{name}: the leader's speed"),
            x_label: "time [s]",
            y_label: "speed [m/s]",
            series: vec![Series { label: "leader".to_owned(), points: leader, color: RGBColor(0, 0, 0), dashed: false, markers: false }],
            log_x: false,
        },
        Panel { title: format!("{name}: spacing error, gap - reference gap"), x_label: "time [s]", y_label: "spacing error [m]", series: errors, log_x: false },
    ]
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
                    markers: false,
                })
                .collect(),
            log_x: false,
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
                markers: false,
            })
            .collect(),
        log_x: false,
    };
    let trained: Vec<&platoon_msgs::LearnerStatus> = run.record.retrains.iter().filter(|r| r.epochs > 0).collect();
    let loss = |label: &str, i: usize, pick: fn(&platoon_msgs::LearnerStatus) -> f64| Series {
        label: label.to_owned(),
        points: trained.iter().map(|r| (r.step as f64 * dt, pick(r))).collect(),
        color: color(i),
        dashed: false,
        markers: false,
    };
    let losses = Panel {
        title: format!("{name}: learner losses at each retrain"),
        x_label: "time [s]",
        y_label: "loss (MSE) [(m/s)^2]",
        series: vec![loss("training", 0, |r| r.train_loss), loss("validation", 1, |r| r.validation_loss)],
        log_x: false,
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
                markers: false,
            })
            .collect(),
        log_x: false,
    };
    vec![panel("position", "|position error| [m]", true), panel("speed", "|speed error| [m/s]", false)]
}

/// The string-stability sweeps as the literature draws them: per controller, the gain of
/// every pair of vehicles against frequency (log scale), the law's analytic gain where it
/// has one, and the line 1 above which a pair amplifies. Writes `dir/string_stability.png`
/// and `.svg`; returns the files written.
pub fn string_stability(results: &[(&Controller, Sweep)], dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let panels: Vec<Panel> = results
        .iter()
        .map(|(controller, sweep)| {
            let rows = &sweep.frequencies;
            let x = |r: &FrequencyGains| r.frequency_hz.log10();
            let pairs = rows.first().map_or(0, |r| r.gains.len());
            let mut series: Vec<Series> = Vec::new();
            if rows.iter().all(|r| r.analytic.is_some()) {
                let points = rows.iter().filter_map(|r| r.analytic.map(|a| (x(r), a))).collect();
                series.push(Series { label: "analytic".to_owned(), points, color: RGBColor(0, 0, 0), dashed: false, markers: false });
            }
            series.extend((0..pairs).map(|i| Series {
                label: if i == 0 { "leader -> 1".to_owned() } else { format!("{i} -> {}", i + 1) },
                points: rows.iter().filter_map(|r| r.gains[i].map(|g| (x(r), g))).collect(),
                color: color(i),
                dashed: false,
                markers: true,
            }));
            let ends = rows.iter().map(x).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
            series.push(Series {
                label: "|gain| = 1".to_owned(),
                points: vec![(ends.0, 1.0), (ends.1, 1.0)],
                color: RGBColor(160, 160, 160),
                dashed: false,
                markers: false,
            });
            Panel {
                title: format!("{}: string stability, speed amplitude over the vehicle ahead's", controller.label),
                x_label: "leader's frequency [Hz]",
                y_label: "gain |Gamma(jw)|",
                series,
                log_x: true,
            }
        })
        .collect();
    write_figure(dir, "string_stability", &panels)
}

/// Draws the figures of `runs` (name, run) into `dir`; returns the files written.
pub fn plot(runs: &[(String, RecordedRun)], dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut files = Vec::new();
    for (name, run) in runs {
        // Titled with what the bag says was run, else the file's name.
        let title = run.title.as_deref().unwrap_or(name);
        files.extend(write_figure(dir, &format!("{name}_trajectories"), &trajectories(run, title))?);
        files.extend(write_figure(dir, &format!("{name}_errors"), &errors(run, title))?);
        files.extend(write_figure(dir, &format!("{name}_spacing"), &spacing(run, title))?);
        if !run.residual_by_step.is_empty() {
            files.extend(write_figure(dir, &format!("{name}_learner"), &learner(run, title))?);
        }
    }
    if runs.len() > 1 {
        files.extend(write_figure(dir, "comparison", &comparison(runs))?);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_have_no_needless_decimals_and_no_negative_zero() {
        assert_eq!(tick(24.0, 0.9), "24");
        assert_eq!(tick(23.5, 0.9), "23.5");
        assert_eq!(tick(-0.000001, 0.05), "0");
        assert_eq!(tick(-0.25, 0.05), "-0.25");
        assert_eq!(tick(1500.0, 200.0), "1500");
    }

    #[test]
    fn lines_are_clipped_where_they_leave_the_axes() {
        let line = [(0.0, 0.0), (2.0, 2.0), (4.0, 0.0), (6.0, 2.0)];
        // The box [0, 6] x [0, 1]: the peaks at y = 2 are cut off at y = 1.
        let runs = clipped(&line, (0.0, 6.0), (0.0, 1.0));
        assert_eq!(runs, vec![vec![(0.0, 0.0), (1.0, 1.0)], vec![(3.0, 1.0), (4.0, 0.0), (5.0, 1.0)]]);
        assert_eq!(clipped(&line, (0.0, 6.0), (0.0, 2.0)), vec![line.to_vec()]);
        assert!(clipped(&[(0.0, 5.0), (1.0, 6.0)], (0.0, 1.0), (0.0, 1.0)).is_empty());
        assert_eq!(clipped(&[(0.0, 0.0), (1.0, f64::NAN), (2.0, 0.0), (3.0, 0.0)], (0.0, 3.0), (-1.0, 1.0)), vec![vec![(2.0, 0.0), (3.0, 0.0)]]);
    }

    /// The pixels of `color` in a PNG of one panel drawn with `strokes` that lie outside its
    /// axes' box (widened by the line's width) and left of the legend.
    fn strays(series: Vec<(f64, f64)>, strokes: Strokes) -> usize {
        register_font();
        let (w, h) = (SIZE.0, SIZE.1 / 2);
        let mut buffer = vec![255u8; (w * h * 3) as usize];
        let panel = Panel {
            title: String::new(),
            x_label: "t",
            y_label: "v",
            series: vec![Series { label: "vehicle 1".into(), points: series, color: color(0), dashed: false, markers: false }],
            log_x: false,
        };
        let (xs, ys) = {
            let area = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
            let range = draw_panel(&area, &panel, strokes).unwrap();
            area.present().unwrap();
            range
        };
        let RGBColor(r, g, b) = color(0);
        (0..h as i32)
            .flat_map(|y| (0..(w - LEGEND_W) as i32).map(move |x| (x, y)))
            .filter(|&(x, y)| x < xs.start - 2 || x > xs.end + 2 || y < ys.start - 2 || y > ys.end + 2)
            .filter(|&(x, y)| buffer[(3 * (y as u32 * w + x as u32)) as usize..][..3] == [r, g, b])
            .count()
    }

    #[test]
    fn the_legend_of_twenty_followers_fits_beside_its_panel_in_colours_neighbours_do_not_share() {
        for i in 0..19 {
            assert_ne!(color(i), color(i + 1));
        }
        let distinct: std::collections::BTreeSet<_> = (0..20)
            .map(|i| {
                let RGBColor(r, g, b) = color(i);
                (r, g, b)
            })
            .collect();
        assert_eq!(distinct.len(), 20);
        // 20 followers and the dashed/solid keys, in a half-height panel of a figure.
        for entries in [3, 14, 22, 40] {
            let height = SIZE.1 / 2;
            let (at, font, column) = legend_layout(entries, height);
            assert_eq!(at.len(), entries);
            // "vehicle 20", and any name cut to its column.
            let (row, width) = (font as i32 + 4, 2 * font as i32 + 10 + 10 * font as i32 * 6 / 10);
            let long = fitted(&"a bag of a very long name".repeat(4), column - (2 * font as usize + 18), font);
            assert!(long.ends_with('…') && long.chars().count() as f64 * 0.6 * f64::from(font) <= (column - (2 * font as usize + 18)) as f64, "{long}");
            for (j, &(x, y)) in at.iter().enumerate() {
                assert!(x >= 0 && x + width <= LEGEND_W as i32 && y + row <= height as i32, "{entries} entries: entry {j} at ({x}, {y})");
                for &(x2, y2) in &at[..j] {
                    assert!((x - x2).abs() >= width || (y - y2).abs() >= row, "{entries} entries: entry {j} overprints");
                }
            }
        }
    }

    #[test]
    fn a_chattering_line_leaves_no_marks_outside_the_axes() {
        // A speed jumping between 0 and 0.7 m/s every 80 ms for 240 s, as a robot's under a
        // law with a car's parameters: a turn of almost 180 degrees at every point.
        let chatter: Vec<(f64, f64)> = (0..3000).map(|k| (0.08 * k as f64, if k % 2 == 0 { 0.0 } else { 0.7 })).collect();
        assert_eq!(strays(chatter.clone(), Strokes::Segments), 0);
        // One thick polyline is what marked the figures.
        assert!(strays(chatter, Strokes::Polylines) > 100);
    }
}
