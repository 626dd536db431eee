//! `platoon paper-table`: the layout of the paper's Table 2 with this implementation's
//! numbers: every controller on the four tests over several seeds, in parallel.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::config::RunConfig;
use crate::controllers::CONTROLLERS;
use crate::nodes::SIM_NODE;
use crate::sweep::{parallel_map, run_controller, Shard};
use platoon_plant::metrics::{gap_percent, ErrorMetrics};

/// One of the four tests: a scenario parameter file (reference and error model) and the
/// paper's numbers for it.
#[derive(Debug, Clone)]
pub struct Test {
    pub name: String,
    /// `params/paper/scenarioS_MODEL.yaml`, applied after the base parameter files.
    pub scenario_file: PathBuf,
    /// Replaces the scenario file's `reference_csv` when given.
    pub reference_csv: Option<PathBuf>,
    /// The paper's Table 2 values, [CAE_p, CAE_v, MAE_p, MAE_v], of the controllers it has.
    pub paper: Vec<(&'static str, [f64; 4])>,
}

/// The paper's average gaps of PERL to these controllers over the four tests [%]: CAE_p, CAE_v.
const PAPER_AVERAGE_GAPS: [(&str, [f64; 2]); 2] = [("physics", [58.5, 40.1]), ("nn", [58.4, 47.7])];

/// The controller the gaps are taken to.
const BEST: &str = "perl";

/// The reference line every controller's ratio is taken to.
const ORACLE: &str = "oracle";

/// The paper's four tests, from the scenario files in `scenario_dir` (`params/paper`).
/// Scenario 1 is `IDM_trajectory_1.csv` (the reference code's numbers match it), Scenario 2
/// the closest sample, `OpenACC_trajectory_1.csv`; `scenario1`/`scenario2` replace them.
pub fn paper_tests(scenario_dir: &Path, scenario1: Option<&Path>, scenario2: Option<&Path>) -> Vec<Test> {
    let t = |s: u8, model: &str, [physics, nn, perl]: [[f64; 4]; 3]| Test {
        name: format!("Scenario {s} ({model} error)"),
        scenario_file: scenario_dir.join(format!("scenario{s}_{model}.yaml")),
        reference_csv: if s == 1 { scenario1 } else { scenario2 }.map(Path::to_owned),
        paper: vec![("physics", physics), ("nn", nn), ("perl", perl)],
    };
    vec![
        t(1, "affine", [[3689.0, 268.6, 7.0, 0.6], [2409.0, 200.5, 5.0, 0.5], [1884.0, 154.0, 3.7, 0.5]]),
        t(1, "quadratic", [[5503.0, 367.6, 8.1, 0.8], [9194.0, 631.3, 16.2, 1.1], [2892.0, 273.8, 5.4, 0.6]]),
        t(2, "affine", [[12953.0, 838.5, 21.4, 1.1], [5089.0, 345.1, 9.0, 1.3], [1985.0, 155.1, 3.7, 0.6]]),
        t(2, "quadratic", [[3752.0, 310.6, 6.9, 0.9], [10016.0, 629.0, 16.3, 1.3], [1769.0, 277.0, 3.4, 1.7]]),
    ]
}

/// The test's configuration: `base`, then the scenario file, then the reference override.
pub fn test_config(base: &RunConfig, test: &Test) -> anyhow::Result<RunConfig> {
    let mut config = base.clone();
    config.param_files.push(test.scenario_file.clone());
    if let Some(csv) = &test.reference_csv {
        config.set(SIM_NODE, "scenario.reference_csv", &serde_json::to_string(&csv.display().to_string())?);
    }
    Ok(config)
}

/// One run of the table: indices of its test, controller (of [`CONTROLLERS`]) and seed.
pub type RunIndex = (usize, usize, usize);

/// `results[test][controller][seed]` for every controller of [`CONTROLLERS`], computed on
/// `jobs` threads; `done(n)` is called as the n-th run finishes.
pub fn run_all(base: &RunConfig, tests: &[Test], seeds: &[u32], jobs: usize, done: impl Fn(usize) + Sync) -> anyhow::Result<Vec<Vec<Vec<ErrorMetrics>>>> {
    assemble(tests.len(), seeds.len(), run_part(base, tests, seeds, jobs, None, done)?)
}

/// The runs of the table that `shard` takes (all without one), in order, with their metrics.
pub fn run_part(
    base: &RunConfig,
    tests: &[Test],
    seeds: &[u32],
    jobs: usize,
    shard: Option<Shard>,
    done: impl Fn(usize) + Sync,
) -> anyhow::Result<Vec<(RunIndex, ErrorMetrics)>> {
    let configs = tests.iter().map(|t| test_config(base, t)).collect::<anyhow::Result<Vec<_>>>()?;
    let work: Vec<RunIndex> = (0..tests.len())
        .flat_map(|t| (0..CONTROLLERS.len()).flat_map(move |m| (0..seeds.len()).map(move |s| (t, m, s))))
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|sh| sh.takes(*i)))
        .map(|(_, run)| run)
        .collect();
    let outcomes = parallel_map(&work, jobs, |&(t, m, s)| run_controller(&configs[t], &CONTROLLERS[m], seeds[s]), done);
    work.into_iter()
        .zip(outcomes)
        .map(|((t, m, s), outcome)| {
            Ok(((t, m, s), outcome.with_context(|| format!("{}, {}, seed {}", tests[t].name, CONTROLLERS[m].label, seeds[s]))?.metrics))
        })
        .collect()
}

/// `results[test][controller][seed]` from every run of the table; a run missing is an error.
pub fn assemble(tests: usize, seeds: usize, runs: Vec<(RunIndex, ErrorMetrics)>) -> anyhow::Result<Vec<Vec<Vec<ErrorMetrics>>>> {
    let mut results = vec![vec![vec![None; seeds]; CONTROLLERS.len()]; tests];
    for ((t, m, s), e) in runs {
        let slot =
            results.get_mut(t).and_then(|r| r.get_mut(m)).and_then(|r| r.get_mut(s)).with_context(|| format!("run ({t}, {m}, {s}) is not in the table"))?;
        if slot.replace(e).is_some() {
            anyhow::bail!("run ({t}, {m}, {s}) is given twice");
        }
    }
    results
        .into_iter()
        .enumerate()
        .map(|(t, per_controller)| {
            per_controller
                .into_iter()
                .enumerate()
                .map(|(m, per_seed)| {
                    per_seed
                        .into_iter()
                        .enumerate()
                        .map(|(s, e)| e.with_context(|| format!("test {} {} seed index {s}: no run", t + 1, CONTROLLERS[m].label)))
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// What one part of the table (`paper-table --shard K/N`) writes: what the table was run
/// with and the metrics of its runs, every number as Rust writes it (to the bit, NaN too).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TableShard {
    pub scenario_dir: PathBuf,
    pub scenario1: Option<PathBuf>,
    pub scenario2: Option<PathBuf>,
    pub params: Vec<PathBuf>,
    pub seeds: Vec<u32>,
    pub shard: Shard,
    /// (test, controller, seed) and cae_p, cae_v, max_e_p, max_e_v, mse_p, mse_v.
    runs: Vec<(RunIndex, [String; 6])>,
}

/// The whole table from its parts: the tests, the seeds and the results.
pub struct MergedTable {
    pub tests: Vec<Test>,
    pub seeds: Vec<u32>,
    pub results: Vec<Vec<Vec<ErrorMetrics>>>,
}

impl TableShard {
    pub fn new(dirs: (&Path, Option<&Path>, Option<&Path>), params: &[PathBuf], seeds: &[u32], shard: Shard, runs: &[(RunIndex, ErrorMetrics)]) -> Self {
        Self {
            scenario_dir: dirs.0.to_owned(),
            scenario1: dirs.1.map(Path::to_owned),
            scenario2: dirs.2.map(Path::to_owned),
            params: params.to_vec(),
            seeds: seeds.to_vec(),
            shard,
            runs: runs.iter().map(|(i, e)| (*i, [e.cae_p, e.cae_v, e.max_e_p, e.max_e_v, e.mse_p, e.mse_v].map(|x| x.to_string()))).collect(),
        }
    }

    /// The table from all its parts: each of the same tests, parameters and seeds, each of
    /// the N once.
    pub fn merge(parts: &[(PathBuf, TableShard)]) -> anyhow::Result<MergedTable> {
        let Some((first_path, first)) = parts.first() else { anyhow::bail!("no shard files to merge") };
        let mut seen = std::collections::BTreeSet::new();
        let mut runs = Vec::new();
        for (path, part) in parts {
            let file = path.display();
            let same = (&part.scenario_dir, &part.scenario1, &part.scenario2, &part.params, &part.seeds, part.shard.count)
                == (&first.scenario_dir, &first.scenario1, &first.scenario2, &first.params, &first.seeds, first.shard.count);
            if !same {
                anyhow::bail!("{file}: another table than {} (tests, parameters, seeds or number of shards differ)", first_path.display());
            }
            if !seen.insert(part.shard.index) {
                anyhow::bail!("{file}: shard {}/{} is given twice", part.shard.index, part.shard.count);
            }
            for (index, metrics) in &part.runs {
                let &(t, c, s) = index;
                let position = (t * CONTROLLERS.len() + c) * first.seeds.len() + s;
                if c >= CONTROLLERS.len() || s >= first.seeds.len() || !part.shard.takes(position) {
                    anyhow::bail!("{file}: run ({t}, {c}, {s}) is not part of shard {}/{}", part.shard.index, part.shard.count);
                }
                let m =
                    metrics.iter().map(|t| t.parse::<f64>().with_context(|| format!("{file}: `{t}` is not a number"))).collect::<anyhow::Result<Vec<f64>>>()?;
                runs.push((*index, ErrorMetrics { cae_p: m[0], cae_v: m[1], max_e_p: m[2], max_e_v: m[3], mse_p: m[4], mse_v: m[5] }));
            }
        }
        let missing: Vec<String> = (1..=first.shard.count).filter(|k| !seen.contains(k)).map(|k| format!("{k}/{}", first.shard.count)).collect();
        if !missing.is_empty() {
            anyhow::bail!("shards {} are missing", missing.join(", "));
        }
        let tests = paper_tests(&first.scenario_dir, first.scenario1.as_deref(), first.scenario2.as_deref());
        let results = assemble(tests.len(), first.seeds.len(), runs)?;
        Ok(MergedTable { tests, seeds: first.seeds.clone(), results })
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// The index of the controller the gaps are taken to.
fn best() -> usize {
    CONTROLLERS.iter().position(|c| c.name == BEST).expect("the best controller is declared")
}

/// Table 2's rows for one test: (label, per controller "ours", per controller the paper's).
fn rows(test: &Test, results: &[Vec<ErrorMetrics>]) -> Vec<(String, Vec<String>, Vec<String>)> {
    let pick = |e: &ErrorMetrics, i: usize| [e.cae_p, e.cae_v, e.max_e_p, e.max_e_v][i];
    let names = ["CAE_p", "CAE_v", "MAE_p", "MAE_v"];
    let digits = [0, 1, 2, 2];
    let paper = |name: &str, i: usize| test.paper.iter().find(|(c, _)| *c == name).map(|(_, v)| v[i]);
    let mut out = Vec::new();
    for i in 0..4 {
        let stats: Vec<(f64, f64)> = results.iter().map(|seeds| mean_std(&seeds.iter().map(|e| pick(e, i)).collect::<Vec<_>>())).collect();
        let d = digits[i];
        let ours = stats.iter().map(|(mean, std)| format!("{mean:.d$} ± {std:.d$}")).collect();
        let theirs = CONTROLLERS.iter().map(|c| paper(c.name, i).map_or_else(|| "-".to_owned(), |v| format!("{v}"))).collect();
        out.push((names[i].to_owned(), ours, theirs));
        let best = stats[best()].0;
        let ours_gap = stats.iter().map(|(mean, _)| format!("{:.1}", gap_percent(*mean, best))).collect();
        let paper_gap = CONTROLLERS
            .iter()
            .map(|c| match (paper(c.name, i), paper(BEST, i)) {
                (Some(x), Some(b)) => format!("{:.1}", gap_percent(x, b)),
                _ => "-".to_owned(),
            })
            .collect();
        out.push((format!("Gap {}", names[i]), ours_gap, paper_gap));
        if let Some(oracle) = CONTROLLERS.iter().position(|c| c.name == ORACLE).filter(|_| i < 2) {
            let ratio = stats.iter().map(|(mean, _)| format!("{:.2}", mean / stats[oracle].0)).collect();
            out.push((format!("{} / oracle", names[i]), ratio, vec!["-".to_owned(); CONTROLLERS.len()]));
        }
    }
    out
}

/// The table as Markdown, the per-seed results as CSV, and the headline average gaps.
pub fn render(tests: &[Test], seeds: &[u32], results: &[Vec<Vec<ErrorMetrics>>]) -> (String, String) {
    let mut md = String::new();
    let best_label = CONTROLLERS[best()].label;
    writeln!(md, "# Table 2, reproduced\n").unwrap();
    writeln!(md, "Mean ± standard deviation over seeds {seeds:?}; the paper's value in brackets. Gap = (X - {best_label}) / X * 100 from the means.\n")
        .unwrap();
    writeln!(
        md,
        "The oracle is a reference line, not a controller: the simulator's true actuator map without its noise, so what a perfect map gives \
         without feedback. No causal corrector removes the noise itself: fed back with gain 1 even the oracle's map leaves CAE_v about 65 and \
         CAE_p about 10 on Scenario 1 (README, \"Controllers\"). On Scenario 2 the reference gap falls below d_min, so the gap constraint \
         itself forces position error.\n"
    )
    .unwrap();
    for (t, test) in tests.iter().enumerate() {
        let reference = test.reference_csv.as_ref().map_or(String::new(), |csv| format!(" on `{}`", csv.display()));
        writeln!(md, "## {} — `{}`{reference}\n", test.name, test.scenario_file.display()).unwrap();
        let labels: Vec<&str> = CONTROLLERS.iter().map(|c| c.label).collect();
        writeln!(md, "| metric | {} |", labels.join(" | ")).unwrap();
        writeln!(md, "|---|{}", "---|".repeat(CONTROLLERS.len())).unwrap();
        for (label, ours, paper) in rows(test, &results[t]) {
            let cells: Vec<String> = ours.iter().zip(&paper).map(|(o, p)| if p == "-" { o.clone() } else { format!("{o} ({p})") }).collect();
            writeln!(md, "| {label} | {} |", cells.join(" | ")).unwrap();
        }
        writeln!(md).unwrap();
    }
    let avg_gap = |m: usize, i: usize| {
        let g: Vec<f64> = results
            .iter()
            .map(|r| {
                let mean = |k: usize| mean_std(&r[k].iter().map(|e| [e.cae_p, e.cae_v][i]).collect::<Vec<_>>()).0;
                gap_percent(mean(m), mean(best()))
            })
            .collect();
        g.iter().sum::<f64>() / g.len() as f64
    };
    writeln!(md, "## Average gaps over the four tests\n").unwrap();
    writeln!(md, "| {best_label} vs | CAE_p | CAE_v |").unwrap();
    writeln!(md, "|---|---|---|").unwrap();
    for (m, c) in CONTROLLERS.iter().enumerate().filter(|(m, _)| *m != best()) {
        let paper = PAPER_AVERAGE_GAPS.iter().find(|(name, _)| *name == c.name).map(|(_, g)| *g);
        let cell = |i: usize| match paper {
            Some(g) => format!("{:.1}% (paper {}%)", avg_gap(m, i), g[i]),
            None => format!("{:.1}%", avg_gap(m, i)),
        };
        writeln!(md, "| {} | {} | {} |", c.label, cell(0), cell(1)).unwrap();
    }

    let mut csv = String::from("test,method,seed,cae_p,cae_v,max_e_p,max_e_v,mse_p,mse_v\n");
    for (t, test) in tests.iter().enumerate() {
        for (m, controller) in CONTROLLERS.iter().enumerate() {
            for (s, seed) in seeds.iter().enumerate() {
                let e = &results[t][m][s];
                writeln!(csv, "{},{},{seed},{},{},{},{},{},{}", test.name, controller.label, e.cae_p, e.cae_v, e.max_e_p, e.max_e_v, e.mse_p, e.mse_v).unwrap();
            }
        }
    }
    (md, csv)
}
