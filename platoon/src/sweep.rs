//! Many in-process runs at once: one controller on one configuration and seed, and a pool of
//! threads that runs a list of such jobs. `paper-table` and `tune` are both built on it.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::config::RunConfig;
use crate::controllers::Controller;
use crate::nodes::{LEARNER_NODE, SIM_NODE};
use crate::pipeline::run;
use platoon_plant::metrics::{evaluate, ErrorMetrics, MetricWindow, RunMetrics};

/// What one run gives a sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunOutcome {
    pub metrics: ErrorMetrics,
    /// MPC steps that fell back to the safe command.
    pub fallbacks: usize,
}

/// `config` run in-process with `controller`, the simulator's noise and the learner seeded
/// with `seed`, evaluated over the default metric window.
pub fn run_controller(config: &RunConfig, controller: &Controller, seed: u32) -> anyhow::Result<RunOutcome> {
    let (metrics, fallbacks) = run_metrics(config, controller, seed)?;
    Ok(RunOutcome { metrics: metrics.total, fallbacks })
}

/// [`run_controller`]'s run with all its metrics, and the MPC steps that fell back.
pub fn run_metrics(config: &RunConfig, controller: &Controller, seed: u32) -> anyhow::Result<(RunMetrics, usize)> {
    let mut config = config.clone();
    config.set(SIM_NODE, "sim.seed", &seed.to_string());
    config.set(LEARNER_NODE, "seed", &seed.to_string());
    let params = config.prepare(controller)?;
    let sim = params.sim()?;
    let scenario = sim.scenario().clone();
    let learner = if controller.learns() { Some(params.learner()?) } else { None };
    let record = run(sim, params.mpc()?, learner)?;
    Ok((evaluate(&record.states, &scenario, MetricWindow::default()), record.solutions.iter().filter(|s| s.fallback).count()))
}

/// A deterministic part of a sweep, `--shard K/N`: the items (configurations of a search,
/// runs of the paper's table) whose index (from 0) is K-1 modulo N, so that N machines of a
/// batch scheduler share a sweep and the files of all N parts merge into the one run's
/// results.
/// A shard read from a file is checked as one given on the command line is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "ShardFields")]
pub struct Shard {
    /// K, from 1.
    pub index: usize,
    /// N.
    pub count: usize,
}

/// A shard as a file holds it, before it is checked.
#[derive(serde::Deserialize)]
struct ShardFields {
    index: usize,
    count: usize,
}

impl TryFrom<ShardFields> for Shard {
    type Error = String;

    fn try_from(f: ShardFields) -> Result<Self, String> {
        if f.index >= 1 && f.index <= f.count {
            Ok(Self { index: f.index, count: f.count })
        } else {
            Err(format!("shard {}/{}: expected K/N with 1 <= K <= N", f.index, f.count))
        }
    }
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let parsed = s.split_once('/').and_then(|(k, n)| Some(ShardFields { index: k.trim().parse().ok()?, count: n.trim().parse().ok()? }));
        parsed.ok_or_else(String::new).and_then(Shard::try_from).map_err(|_| format!("`{s}`: expected K/N with 1 <= K <= N, e.g. 2/8"))
    }
}

impl Shard {
    /// Whether item `i` (from 0) is this part's.
    pub fn takes(&self, i: usize) -> bool {
        i % self.count == self.index - 1
    }

    /// The file a part of a sweep of `kind` (`shard`, `paper_shard`) writes into its output
    /// folder.
    pub fn file_name(&self, kind: &str) -> String {
        format!("{kind}_{}_of_{}.json", self.index, self.count)
    }
}

/// A progress bar of `len` runs on standard error, drawn only where that is a terminal.
pub fn progress_bar(len: usize) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len as u64)
        .with_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs, {elapsed} elapsed, about {eta} left").expect("a valid template"))
}

/// `f` of every job on `jobs` threads, in the jobs' order whatever order they finish in;
/// `done` is called with the number finished so far after each.
pub fn parallel_map<J: Sync, R: Send>(work: &[J], jobs: usize, f: impl Fn(&J) -> R + Sync, done: impl Fn(usize) + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<R>>> = Mutex::new(work.iter().map(|_| None).collect());
    let finished = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, work.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(job) = work.get(i) else { break };
                let result = f(job);
                results.lock().expect("no panics while locked")[i] = Some(result);
                done(finished.fetch_add(1, Ordering::Relaxed) + 1);
            });
        }
    });
    results.into_inner().expect("threads joined").into_iter().map(|r| r.expect("every job ran")).collect()
}

/// The number of cores, the default for `--jobs`.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
