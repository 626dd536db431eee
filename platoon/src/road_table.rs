//! `platoon road-table`: every controller on the manoeuvres the platooning literature drives
//! and on the paper's Scenario 1, over ideal links and over late, bursty links: CAE_p, CAE_v,
//! the smallest gap and the head-to-tail L2 gain of the spacing errors; and what the MPC's
//! delay compensation gives `offset_free` over late links; as Markdown. The tables go into
//! a file between markers (`--write`), and `--check` fails where the file's differ from a
//! fresh run, so that the README's numbers are never stale.

use std::fmt::Write as _;
use std::path::Path;

use crate::config::RunConfig;
use crate::controllers::{Controller, CONTROLLERS};
use crate::nodes::{MPC_NODE, SIM_NODE};
use crate::sweep::{parallel_map, run_metrics};

/// The line before the tables in a file they are written into.
pub const BEGIN: &str = "<!-- road-table: `platoon road-table --write FILE` writes what follows; do not edit by hand -->";
/// The line after them.
pub const END: &str = "<!-- /road-table -->";
/// The title of the last table, what the delay compensation gives.
pub const COMPENSATION_TITLE: &str = "offset_free with the MPC's delay compensation and without";

/// One column group of the tables: a manoeuvre and the settings (node, key, value) that make
/// it, after an optional parameter file.
pub struct Manoeuvre {
    pub title: &'static str,
    param_file: Option<&'static str>,
    sets: Vec<(&'static str, &'static str, &'static str)>,
}

/// The manoeuvres: Plexe's sinusoid with time-headway gaps, braking to 18 km/h and
/// stop-and-go from 100 km/h (the built-in profiles' defaults), and the paper's Scenario 1
/// (`params/paper/scenario1_affine.yaml`, its reference from the data folder).
pub fn manoeuvres() -> Vec<Manoeuvre> {
    let profile = |p| (SIM_NODE, "scenario.manoeuvre.profile", p);
    vec![
        Manoeuvre {
            title: "sinusoid: 100 km/h ± 10 km/h at 0.2 Hz, gaps 5 m + 1 s",
            param_file: None,
            sets: vec![profile("sinusoid"), (SIM_NODE, "scenario.manoeuvre.spacing.policy", "time_headway")],
        },
        Manoeuvre { title: "braking: 100 to 18 km/h at 8 m/s^2, 20 m gaps", param_file: None, sets: vec![profile("braking")] },
        Manoeuvre { title: "stop_and_go: 100 km/h to a stop at 8 m/s^2 and back, 20 m gaps", param_file: None, sets: vec![profile("stop_and_go")] },
        Manoeuvre { title: "the paper's Scenario 1, affine actuator error", param_file: Some("params/paper/scenario1_affine.yaml"), sets: vec![] },
    ]
}

/// A setting of a link: (node, key, value).
type LinkSet = (&'static str, String, &'static str);

/// The late links: 0.1 s, and 10 % of the messages lost in bursts of 0.5 s on average
/// (Gilbert-Elliott, per message at 10 Hz), on every link a controller uses: the states to
/// it, its commands back, and CACC's V2V link.
pub fn late_links() -> Vec<LinkSet> {
    let links = [(SIM_NODE, "sim.channel.state"), (SIM_NODE, "sim.channel.command"), (MPC_NODE, "cacc.v2v")];
    let values = [("latency_s", "0.1"), ("burst.good_to_bad", "0.0222"), ("burst.bad_to_good", "0.2")];
    links.iter().flat_map(|&(node, link)| values.iter().map(move |&(key, value)| (node, format!("{link}.{key}"), value))).collect()
}

/// The links of the compensation table, each a row: latency on the state and command
/// links, 0.1 s and 0.2 s, and [`late_links`].
fn compensation_links() -> Vec<(&'static str, Vec<LinkSet>)> {
    let latency = |value| {
        [SIM_NODE, SIM_NODE]
            .into_iter()
            .zip(["sim.channel.state.latency_s", "sim.channel.command.latency_s"])
            .map(move |(n, k)| (n, k.to_owned(), value))
            .collect()
    };
    vec![("0.1 s both ways", latency("0.1")), ("0.2 s both ways", latency("0.2")), ("0.1 s + bursty 10 % both ways", late_links())]
}

/// The columns of the compensation table: the paper's Scenario 1 (both actuator errors; the
/// built-in scenario is its quadratic one) and the sinusoid with 20 m gaps (the last column,
/// whose gain and smallest gap the table shows too).
fn compensation_manoeuvres() -> Vec<Manoeuvre> {
    let paper = |title, file| Manoeuvre { title, param_file: Some(file), sets: vec![] };
    vec![
        paper("Scenario 1 affine", "params/paper/scenario1_affine.yaml"),
        paper("Scenario 1 quadratic", "params/paper/scenario1_quadratic.yaml"),
        Manoeuvre { title: "sinusoid, 20 m gaps", param_file: None, sets: vec![(SIM_NODE, "scenario.manoeuvre.profile", "sinusoid")] },
    ]
}

/// The runs [`tables`] makes.
pub fn run_count() -> usize {
    2 * manoeuvres().len() * CONTROLLERS.len() + compensation_manoeuvres().len() * (1 + 2 * compensation_links().len())
}

/// What the table shows of one run.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    cae_p: f64,
    cae_v: f64,
    min_gap_m: f64,
    collisions: u64,
    head_to_tail: Option<f64>,
}

/// The tables of every controller on every manoeuvre, ideal and over [`late_links`], from
/// `base` (`project` resolves the manoeuvres' parameter files), on `jobs` threads.
pub fn tables(base: &RunConfig, project: impl Fn(&Path) -> std::path::PathBuf, jobs: usize) -> anyhow::Result<String> {
    let manoeuvres = manoeuvres();
    let configure = |m: &Manoeuvre, links: &[LinkSet]| {
        let mut config = base.clone();
        config.param_files.extend(m.param_file.map(|f| project(Path::new(f))));
        for &(node, key, value) in &m.sets {
            config.set(node, key, value);
        }
        for (node, key, value) in links {
            config.set(node, key, value);
        }
        config
    };
    let mut work: Vec<(RunConfig, &'static Controller)> = Vec::new();
    for m in &manoeuvres {
        for links in [Vec::new(), late_links()] {
            let config = configure(m, &links);
            work.extend(CONTROLLERS.iter().map(|c| (config.clone(), c)));
        }
    }
    // offset_free over ideal links, then per row of links compensated and not, per column.
    let offset_free = Controller::by_name("offset_free").expect("a controller");
    let (columns, rows) = (compensation_manoeuvres(), compensation_links());
    for m in &columns {
        work.push((configure(m, &[]), offset_free));
        for (_, links) in &rows {
            for compensate in ["true", "false"] {
                let mut config = configure(m, links);
                config.set(MPC_NODE, "delay_compensation.enabled", compensate);
                work.push((config, offset_free));
            }
        }
    }
    let runs = parallel_map(&work, jobs, |(config, controller)| run_metrics(config, controller, 1), |_| ());
    let mut cells = Vec::with_capacity(runs.len());
    for run in runs {
        let (m, _) = run?;
        let t = m.total;
        cells.push(Cell { cae_p: t.cae_p, cae_v: t.cae_v, min_gap_m: m.min_gap_m, collisions: m.collisions, head_to_tail: m.string_stability.head_to_tail_l2 });
    }
    let n = CONTROLLERS.len();
    let compensation = cells.split_off(2 * manoeuvres.len() * n);
    let cae = |x: f64| if x >= 100.0 { format!("{x:.0}") } else { format!("{x:.1}") };
    let gap = |c: &Cell| if c.collisions > 0 { format!("{:.2} (collision)", c.min_gap_m) } else { format!("{:.2}", c.min_gap_m) };
    let gain = |c: &Cell| c.head_to_tail.map_or_else(|| "-".to_owned(), |g| format!("{g:.2}"));
    let mut out = String::new();
    for (k, m) in manoeuvres.iter().enumerate() {
        let (ideal, late) = (&cells[2 * k * n..(2 * k + 1) * n], &cells[(2 * k + 1) * n..(2 * k + 2) * n]);
        writeln!(out, "{}, seed 1: ideal links / 0.1 s with bursty loss (10 %, bursts of 0.5 s)\n", m.title)?;
        writeln!(out, "| controller | CAE_p | CAE_v | smallest gap [m] | head-to-tail L2 gain |\n|---|---|---|---|---|")?;
        for (c, (a, b)) in CONTROLLERS.iter().zip(ideal.iter().zip(late)) {
            let pair = |f: &dyn Fn(&Cell) -> String| format!("{} / {}", f(a), f(b));
            writeln!(out, "| {} | {} | {} | {} | {} |", c.name, pair(&|c| cae(c.cae_p)), pair(&|c| cae(c.cae_v)), pair(&gap), pair(&gain))?;
        }
        writeln!(out)?;
    }
    writeln!(out, "{COMPENSATION_TITLE}, seed 1: CAE_p, the sinusoid's head-to-tail L2 gain and smallest gap, compensated / not\n")?;
    let titles: Vec<&str> = columns.iter().map(|m| m.title).collect();
    writeln!(out, "| links | {} | sinusoid's gain | sinusoid's smallest gap [m] |\n|---|---|---|---|---|---|", titles.join(" | "))?;
    let per_column = 1 + 2 * rows.len();
    let column = |k: usize| &compensation[k * per_column..(k + 1) * per_column];
    let sinusoid = column(columns.len() - 1);
    let ideal: Vec<String> = (0..columns.len()).map(|k| cae(column(k)[0].cae_p)).collect();
    writeln!(out, "| ideal | {} | {} | {} |", ideal.join(" | "), gain(&sinusoid[0]), gap(&sinusoid[0]))?;
    for (r, (title, _)) in rows.iter().enumerate() {
        let pair = |cells: &[Cell], f: &dyn Fn(&Cell) -> String| format!("{} / {}", f(&cells[1 + 2 * r]), f(&cells[2 + 2 * r]));
        let caes: Vec<String> = (0..columns.len()).map(|k| pair(column(k), &|c| cae(c.cae_p))).collect();
        writeln!(out, "| {title} | {} | {} | {} |", caes.join(" | "), pair(sinusoid, &gain), pair(sinusoid, &gap))?;
    }
    Ok(out.trim_end().to_owned())
}

/// `text` with what lies between [`BEGIN`] and [`END`] replaced by `tables`.
pub fn replaced(text: &str, tables: &str) -> anyhow::Result<String> {
    let (Some(begin), Some(end)) = (text.find(BEGIN), text.find(END)) else {
        anyhow::bail!("no `{BEGIN}` ... `{END}` lines to put the tables between");
    };
    anyhow::ensure!(begin < end, "`{END}` comes before `{BEGIN}`");
    Ok(format!("{}{BEGIN}\n\n{tables}\n\n{}", &text[..begin], &text[end..]))
}
