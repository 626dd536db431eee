//! `platoon road-table`: every controller on the manoeuvres the platooning literature drives
//! and on the paper's Scenario 1, over ideal links and over late, bursty links: CAE_p, CAE_v,
//! the smallest gap and the head-to-tail L2 gain of the spacing errors, as Markdown. The
//! tables go into a file between markers (`--write`), and `--check` fails where the file's
//! differ from a fresh run, so that the README's numbers are never stale.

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

/// The late links: 0.1 s, and 10 % of the messages lost in bursts of 0.5 s on average
/// (Gilbert-Elliott, per message at 10 Hz), on every link a controller uses: the states to
/// it, its commands back, and CACC's V2V link.
pub fn late_links() -> Vec<(&'static str, String, &'static str)> {
    let links = [(SIM_NODE, "sim.channel.state"), (SIM_NODE, "sim.channel.command"), (MPC_NODE, "cacc.v2v")];
    let values = [("latency_s", "0.1"), ("burst.good_to_bad", "0.0222"), ("burst.bad_to_good", "0.2")];
    links.iter().flat_map(|&(node, link)| values.iter().map(move |&(key, value)| (node, format!("{link}.{key}"), value))).collect()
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
    let mut work: Vec<(RunConfig, &'static Controller)> = Vec::new();
    for m in &manoeuvres {
        for late in [false, true] {
            let mut config = base.clone();
            config.param_files.extend(m.param_file.map(|f| project(Path::new(f))));
            for &(node, key, value) in &m.sets {
                config.set(node, key, value);
            }
            if late {
                for (node, key, value) in late_links() {
                    config.set(node, &key, value);
                }
            }
            work.extend(CONTROLLERS.iter().map(|c| (config.clone(), c)));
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
    let mut out = String::new();
    for (k, m) in manoeuvres.iter().enumerate() {
        let (ideal, late) = (&cells[2 * k * n..(2 * k + 1) * n], &cells[(2 * k + 1) * n..(2 * k + 2) * n]);
        writeln!(out, "{}, seed 1: ideal links / 0.1 s with bursty loss (10 %, bursts of 0.5 s)\n", m.title)?;
        writeln!(out, "| controller | CAE_p | CAE_v | smallest gap [m] | head-to-tail L2 gain |\n|---|---|---|---|---|")?;
        for (c, (a, b)) in CONTROLLERS.iter().zip(ideal.iter().zip(late)) {
            let pair = |f: &dyn Fn(&Cell) -> String| format!("{} / {}", f(a), f(b));
            let cae = |x: f64| if x >= 100.0 { format!("{x:.0}") } else { format!("{x:.1}") };
            let gap = |c: &Cell| if c.collisions > 0 { format!("{:.2} (collision)", c.min_gap_m) } else { format!("{:.2}", c.min_gap_m) };
            let gain = |c: &Cell| c.head_to_tail.map_or_else(|| "-".to_owned(), |g| format!("{g:.2}"));
            writeln!(out, "| {} | {} | {} | {} | {} |", c.name, pair(&|c| cae(c.cae_p)), pair(&|c| cae(c.cae_v)), pair(&gap), pair(&gain))?;
        }
        writeln!(out)?;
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
