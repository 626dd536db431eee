//! `platoon tune SPACE.yaml`: a search over node parameters with the in-process pipeline.
//!
//! A space file names the model (base parameter files), the scenarios every configuration
//! runs on, the controller, the parameters with their lists or ranges, how to search them
//! (grid, random, Latin hypercube) and an objective with constraints over the metrics. Each
//! configuration runs on every scenario and seed; the objective is taken over the runs'
//! aggregate, and the configurations are ranked by it. Draws come from a seeded Mersenne
//! Twister, and each run is deterministic, so a space and its seeds give the same ranking
//! on any number of threads.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use evalexpr::{build_operator_tree, ContextWithMutableVariables, DefaultNumericTypes, HashMapContext, Node};
use node_runtime::params::{key_lines, Source};
use rand_mt::Mt64;
use serde::Deserialize;
use serde_yaml_ng::{Number, Value};

use crate::config::RunConfig;
use crate::controllers::Controller;
use crate::nodes::{LEARNER_NODE, MPC_NODE, SIM_NODE};
use crate::sweep::{parallel_map, run_controller, RunOutcome, Shard};
use param_schema::docs::NodeParams;
use platoon_plant::metrics::ErrorMetrics;

/// The names the objective and the constraints can use. Over a configuration's runs (every
/// scenario and seed) `cae_*` and `mse_*` are means, `max_e_*` the largest, `fallbacks` the
/// total number of MPC steps that fell back to the safe command.
pub const METRICS: [&str; 7] = ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "fallbacks"];

/// The nodes of the in-process pipeline, whose parameters can be searched.
const TUNABLE_NODES: [&str; 3] = [SIM_NODE, MPC_NODE, LEARNER_NODE];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchMethod {
    /// Every combination of the parameters' points.
    #[default]
    Grid,
    /// `budget` configurations, each parameter drawn uniformly (log-uniformly with `log`).
    Random,
    /// `budget` configurations of a Latin hypercube: each parameter's range is cut into
    /// `budget` strata and every stratum is drawn once.
    Lhs,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Search {
    #[serde(default)]
    pub method: SearchMethod,
    /// random and lhs: the number of configurations; grid: the most it may have.
    pub budget: Option<usize>,
    /// Seed of the random and lhs draws.
    #[serde(default = "default_seed")]
    pub seed: u64,
}

impl Default for Search {
    fn default() -> Self {
        Self { method: SearchMethod::Grid, budget: None, seed: default_seed() }
    }
}

fn default_seed() -> u64 {
    1
}

fn default_controller() -> &'static Controller {
    Controller::by_name("perl").expect("perl is a controller")
}

/// The space file as written.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SpaceFile {
    #[serde(default)]
    base: Vec<PathBuf>,
    #[serde(default)]
    scenarios: Vec<PathBuf>,
    #[serde(default = "default_controller", deserialize_with = "Controller::deserialize")]
    controller: &'static Controller,
    #[serde(default)]
    search: Search,
    parameters: serde_yaml_ng::Mapping,
    objective: String,
    #[serde(default)]
    constraints: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RangeSpec {
    min: f64,
    max: f64,
    steps: Option<usize>,
    #[serde(default)]
    log: bool,
    #[serde(default)]
    integer: bool,
}

/// The values one parameter takes.
#[derive(Debug, Clone, PartialEq)]
pub enum Dimension {
    /// These values, as written.
    Values(Vec<Value>),
    /// `[min, max]`: `steps` evenly spaced points (in log space with `log`), or, without
    /// `steps`, the whole interval (random and lhs only). `integer`: whole numbers only.
    Range { min: f64, max: f64, steps: Option<usize>, log: bool, integer: bool },
}

impl Dimension {
    fn parse(value: &Value) -> Result<Self, String> {
        match value {
            Value::Sequence(items) if items.is_empty() => Err("an empty list".into()),
            Value::Sequence(items) => Ok(Self::Values(items.clone())),
            Value::Mapping(_) => {
                let r: RangeSpec = serde_yaml_ng::from_value(value.clone()).map_err(|e| format!("a range is {{min, max, steps?, log?, integer?}}: {e}"))?;
                if !(r.min.is_finite() && r.max.is_finite() && r.min <= r.max) {
                    return Err(format!("min = {} and max = {} must be finite with min <= max", r.min, r.max));
                }
                if r.log && r.min <= 0.0 {
                    return Err(format!("log needs min > 0, not {}", r.min));
                }
                if r.integer && (r.min.fract() != 0.0 || r.max.fract() != 0.0) {
                    return Err(format!("integer needs whole min and max, not {} and {}", r.min, r.max));
                }
                if r.steps == Some(0) {
                    return Err("steps must be at least 1".into());
                }
                Ok(Self::Range { min: r.min, max: r.max, steps: r.steps, log: r.log, integer: r.integer })
            }
            other => Err(format!("expected a list of values or a range {{min, max, steps?, log?, integer?}}, not {}", yaml_text(other))),
        }
    }

    /// The finite set of values, when there is one: the list, or the range's steps.
    pub fn points(&self) -> Option<Vec<Value>> {
        match *self {
            Self::Values(ref v) => Some(v.clone()),
            Self::Range { steps: None, .. } => None,
            Self::Range { min, max, steps: Some(n), log, integer } => {
                let mut points: Vec<Value> = (0..n)
                    .map(|i| {
                        let q = if n == 1 { 0.0 } else { i as f64 / (n - 1) as f64 };
                        let x = if log { (min.ln() + q * (max.ln() - min.ln())).exp() } else { min + q * (max - min) };
                        // The ends exactly as written, inner points to 12 significant digits:
                        // 10, not the 10.000000000000002 of exp(ln(1) + (ln(100) - ln(1)) / 2).
                        let x = if i == 0 {
                            min
                        } else if i + 1 == n {
                            max
                        } else {
                            format!("{x:.11e}").parse().expect("a formatted float")
                        };
                        number(x, integer)
                    })
                    .collect();
                points.dedup();
                Some(points)
            }
        }
    }

    /// The value at quantile `q` in [0, 1): of the points when there are, else of the interval.
    fn at(&self, q: f64) -> Value {
        if let Some(points) = self.points() {
            return points[((q * points.len() as f64) as usize).min(points.len() - 1)].clone();
        }
        let Self::Range { min, max, log, integer, .. } = *self else { unreachable!("lists have points") };
        if integer {
            // Each whole number of [min, max] equally likely.
            return number((min + (q * (max - min + 1.0)).floor()).min(max), true);
        }
        number(if log { (min.ln() + q * (max.ln() - min.ln())).exp() } else { min + q * (max - min) }, false)
    }

    /// How the dimension reads in a comment.
    fn describe(&self) -> String {
        match self {
            Self::Values(v) => format!("[{}]", v.iter().map(yaml_text).collect::<Vec<_>>().join(", ")),
            Self::Range { min, max, steps, log, integer } => {
                let mut text = format!("[{min}, {max}]");
                if let Some(n) = steps {
                    text += &format!(", {n} steps");
                }
                if *log {
                    text += ", log";
                }
                if *integer {
                    text += ", integer";
                }
                text
            }
        }
    }
}

fn number(x: f64, integer: bool) -> Value {
    if integer {
        Value::Number(Number::from(x.round() as i64))
    } else {
        Value::Number(Number::from(x))
    }
}

/// A value as it goes on a command line (`-p key:=value`) and in a parameter file: JSON,
/// which is YAML, except that a float keeps its decimal point so that it reads back as a
/// double, and is written in full (Rust's shortest round-trip digits, no exponent).
pub fn yaml_text(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().expect("an f64");
            let text = x.to_string();
            if x.is_finite() && !text.contains('.') {
                format!("{text}.0")
            } else {
                text
            }
        }
        other => serde_json::to_string(other).expect("YAML values are JSON"),
    }
}

/// An objective or constraint expression, checked to name only [`METRICS`].
#[derive(Debug, Clone)]
pub struct Expr {
    pub text: String,
    tree: Node<DefaultNumericTypes>,
}

impl Expr {
    fn parse(text: &str, boolean: bool) -> Result<Self, String> {
        let tree = build_operator_tree::<DefaultNumericTypes>(text).map_err(|e| format!("`{text}`: {e}"))?;
        for name in tree.iter_variable_identifiers() {
            if !METRICS.contains(&name) {
                return Err(format!("`{text}`: unknown name `{name}` (metrics: {})", METRICS.join(", ")));
            }
        }
        let expr = Self { text: text.to_owned(), tree };
        let probe = context(&RunOutcome { metrics: ErrorMetrics { cae_p: 1.0, cae_v: 1.0, max_e_p: 1.0, max_e_v: 1.0, mse_p: 1.0, mse_v: 1.0 }, fallbacks: 1 });
        let ok = if boolean { expr.tree.eval_boolean_with_context(&probe).is_ok() } else { expr.tree.eval_number_with_context(&probe).is_ok() };
        if !ok {
            return Err(format!("`{text}`: does not give a {}", if boolean { "true or false" } else { "number" }));
        }
        Ok(expr)
    }
}

fn context(m: &RunOutcome) -> HashMapContext<DefaultNumericTypes> {
    let e = &m.metrics;
    let mut ctx = HashMapContext::new();
    for (name, value) in METRICS.iter().zip([e.cae_p, e.cae_v, e.max_e_p, e.max_e_v, e.mse_p, e.mse_v]) {
        ctx.set_value((*name).to_owned(), evalexpr::Value::Float(value)).expect("a fresh context takes values");
    }
    // A count, so that `fallbacks == 0` holds (evalexpr's 0.0 == 0 does not).
    ctx.set_value("fallbacks".to_owned(), evalexpr::Value::Int(m.fallbacks as i64)).expect("a fresh context takes values");
    ctx
}

/// One searched parameter.
#[derive(Debug, Clone)]
pub struct Parameter {
    pub node: &'static str,
    pub key: String,
    pub dimension: Dimension,
    /// Its line in the space file, which a refused value is blamed on.
    pub origin: Source,
}

impl Parameter {
    pub fn name(&self) -> String {
        format!("{}.{}", self.node, self.key)
    }
}

/// A loaded, checked space file.
#[derive(Debug, Clone)]
pub struct Space {
    pub path: PathBuf,
    pub base: Vec<PathBuf>,
    /// Scenario parameter files; empty: the built-in scenario.
    pub scenarios: Vec<PathBuf>,
    pub controller: &'static Controller,
    pub search: Search,
    pub parameters: Vec<Parameter>,
    pub objective: Expr,
    pub constraints: Vec<Expr>,
}

/// One value per parameter of the space, in its order.
pub type Configuration = Vec<Value>;

impl Space {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the space file {}", path.display()))?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> anyhow::Result<Self> {
        let file = path.display();
        let raw: SpaceFile = serde_yaml_ng::from_str(text).with_context(|| format!("{file}: not a space file"))?;
        if raw.parameters.is_empty() {
            bail!("{file}: parameters: name at least one, as NODE.KEY: [values] or NODE.KEY: {{min, max, steps?, log?, integer?}}");
        }
        let lines = key_lines(text);
        let mut parameters = Vec::new();
        for (name, value) in &raw.parameters {
            let name = name.as_str().with_context(|| format!("{file}: parameters: the key {} is not a NODE.KEY name", yaml_text(name)))?;
            let (node, key) = name.split_once('.').unwrap_or((name, ""));
            let Some(&node) = TUNABLE_NODES.iter().find(|n| **n == node) else {
                bail!("{file}: parameters.{name}: expected NODE.KEY with NODE one of {}", TUNABLE_NODES.join(", "));
            };
            if key.is_empty() {
                bail!("{file}: parameters.{name}: no parameter after the node name");
            }
            let dimension = Dimension::parse(value).map_err(|e| anyhow::anyhow!("{file}: parameters.{name}: {e}"))?;
            let line = lines.get(&vec!["parameters".to_owned(), name.to_owned()]).copied();
            parameters.push(Parameter { node, key: key.to_owned(), dimension, origin: Source::File { path: path.to_owned(), line } });
        }
        let objective = Expr::parse(&raw.objective, false).map_err(|e| anyhow::anyhow!("{file}: objective {e}"))?;
        let constraints = raw
            .constraints
            .iter()
            .enumerate()
            .map(|(i, c)| Expr::parse(c, true).map_err(|e| anyhow::anyhow!("{file}: constraints[{i}] {e}")))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let space = Self {
            path: path.to_owned(),
            base: raw.base.iter().map(|p| crate::paths::project_file(p)).collect(),
            scenarios: raw.scenarios.iter().map(|p| crate::paths::project_file(p)).collect(),
            controller: raw.controller,
            search: raw.search,
            parameters,
            objective,
            constraints,
        };
        if space.search.method != SearchMethod::Grid && space.search.budget.unwrap_or(0) == 0 {
            bail!("{file}: search.budget: random and lhs search need the number of configurations to draw (at least 1)");
        }
        Ok(space)
    }

    /// The configurations the search visits, in order.
    pub fn configurations(&self) -> anyhow::Result<Vec<Configuration>> {
        let file = self.path.display();
        let budget = self.search.budget.unwrap_or(0);
        let mut rng = Mt64::new(self.search.seed);
        let mut uniform = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        Ok(match self.search.method {
            SearchMethod::Grid => {
                let mut axes = Vec::new();
                for p in &self.parameters {
                    axes.push(p.dimension.points().with_context(|| format!("{file}: parameters.{}: a grid needs a list or a range with steps", p.name()))?);
                }
                let size = axes.iter().try_fold(1usize, |n, a| n.checked_mul(a.len())).unwrap_or(usize::MAX);
                if self.search.budget.is_some_and(|b| size > b) {
                    bail!("{file}: the grid has {size} configurations, more than search.budget = {budget}");
                }
                // The last parameter varies fastest.
                (0..size)
                    .map(|mut i| {
                        let mut config = vec![Value::Null; axes.len()];
                        for (slot, axis) in config.iter_mut().zip(&axes).rev() {
                            *slot = axis[i % axis.len()].clone();
                            i /= axis.len();
                        }
                        config
                    })
                    .collect()
            }
            SearchMethod::Random => (0..budget).map(|_| self.parameters.iter().map(|p| p.dimension.at(uniform())).collect()).collect(),
            SearchMethod::Lhs => {
                let mut columns: Vec<Vec<Value>> = Vec::new();
                for p in &self.parameters {
                    // A Fisher-Yates permutation of the strata, then a draw inside each.
                    let mut strata: Vec<usize> = (0..budget).collect();
                    for i in (1..budget).rev() {
                        strata.swap(i, ((uniform() * (i + 1) as f64) as usize).min(i));
                    }
                    columns.push(strata.iter().map(|&s| p.dimension.at((s as f64 + uniform()) / budget as f64)).collect());
                }
                (0..budget).map(|i| columns.iter().map(|c| c[i].clone()).collect()).collect()
            }
        })
    }

    /// `base`, then `scenario`, then the configuration's values.
    pub fn run_config(&self, config: &Configuration, scenario: Option<&Path>) -> RunConfig {
        let mut run = RunConfig { param_files: self.base.clone(), ..Default::default() };
        run.param_files.extend(scenario.map(Path::to_owned));
        for (p, v) in self.parameters.iter().zip(config) {
            run.set_from(p.node, &p.key, &yaml_text(v), p.origin.clone());
        }
        run
    }

    fn scenario_list(&self) -> Vec<Option<&Path>> {
        if self.scenarios.is_empty() {
            vec![None]
        } else {
            self.scenarios.iter().map(|s| Some(s.as_path())).collect()
        }
    }

    /// Every configuration's parameters checked as the nodes check them (on the first
    /// scenario), so that a bad value stops the search before it starts.
    pub fn check(&self, configs: &[Configuration]) -> anyhow::Result<()> {
        let scenario = self.scenario_list()[0];
        // The simulation (and its reference file) is built once, unless it is searched too.
        let tunes_sim = self.parameters.iter().any(|p| p.node == SIM_NODE);
        for (i, config) in configs.iter().enumerate() {
            let mut run = self.run_config(config, scenario);
            let checked = run.prepare(self.controller).and_then(|params| {
                if i == 0 || tunes_sim {
                    params.sim()?;
                }
                params.mpc()?;
                if self.controller.learns() {
                    params.learner()?;
                }
                Ok(())
            });
            checked.with_context(|| format!("{}: configuration {} ({}) is refused", self.path.display(), i + 1, self.summary(config)))?;
        }
        Ok(())
    }

    /// `node.key=value, ...` of a configuration.
    pub fn summary(&self, config: &Configuration) -> String {
        self.parameters.iter().zip(config).map(|(p, v)| format!("{}={}", p.name(), yaml_text(v))).collect::<Vec<_>>().join(", ")
    }

    /// Runs every configuration on every scenario and seed on `jobs` threads; `done` hears
    /// the number of runs finished.
    pub fn evaluate(&self, configs: &[Configuration], seeds: &[u32], jobs: usize, done: impl Fn(usize) + Sync) -> Vec<Evaluation> {
        let scenarios = self.scenario_list();
        let runs: Vec<(usize, usize, u32)> =
            (0..configs.len()).flat_map(|c| (0..scenarios.len()).flat_map(move |s| seeds.iter().map(move |&k| (c, s, k)))).collect();
        let outcomes = parallel_map(&runs, jobs, |&(c, s, k)| run_controller(&self.run_config(&configs[c], scenarios[s]), self.controller, k), done);
        let per_config = scenarios.len() * seeds.len();
        outcomes.chunks(per_config).map(|runs| self.judge(runs)).collect()
    }

    /// The aggregate of one configuration's runs, its objective and whether it is feasible.
    fn judge(&self, runs: &[anyhow::Result<RunOutcome>]) -> Evaluation {
        let mut ok = Vec::new();
        for r in runs {
            match r {
                Ok(o) => ok.push(*o),
                Err(e) => return Evaluation { aggregate: RunOutcome::default(), objective: f64::NAN, feasible: false, error: Some(format!("{e:#}")) },
            }
        }
        let n = ok.len() as f64;
        let mean = |f: fn(&ErrorMetrics) -> f64| ok.iter().map(|o| f(&o.metrics)).sum::<f64>() / n;
        let max = |f: fn(&ErrorMetrics) -> f64| ok.iter().map(|o| f(&o.metrics)).fold(f64::NEG_INFINITY, f64::max);
        let aggregate = RunOutcome {
            metrics: ErrorMetrics {
                cae_p: mean(|e| e.cae_p),
                cae_v: mean(|e| e.cae_v),
                max_e_p: max(|e| e.max_e_p),
                max_e_v: max(|e| e.max_e_v),
                mse_p: mean(|e| e.mse_p),
                mse_v: mean(|e| e.mse_v),
            },
            fallbacks: ok.iter().map(|o| o.fallbacks).sum(),
        };
        self.judge_aggregate(aggregate)
    }

    /// The objective of `aggregate` and whether it meets every constraint.
    fn judge_aggregate(&self, aggregate: RunOutcome) -> Evaluation {
        let ctx = context(&aggregate);
        let objective = self.objective.tree.eval_number_with_context(&ctx).unwrap_or(f64::NAN);
        let feasible = self.constraints.iter().all(|c| c.tree.eval_boolean_with_context(&ctx).unwrap_or(false));
        Evaluation { aggregate, objective, feasible, error: None }
    }
}

/// What a configuration achieved.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub aggregate: RunOutcome,
    /// NaN when it could not be computed.
    pub objective: f64,
    /// Every constraint holds.
    pub feasible: bool,
    /// The first run that failed, if one did.
    pub error: Option<String>,
}

/// One configuration's [`Evaluation`] in a shard file, every number as Rust writes it, so
/// that it reads back to the same bits (NaN included, which JSON has no number for).
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
struct ShardEntry {
    /// Index in the search order, from 0.
    configuration: usize,
    objective: String,
    feasible: bool,
    error: Option<String>,
    /// cae_p, cae_v, max_e_p, max_e_v, mse_p, mse_v of the aggregate.
    metrics: [String; 6],
    fallbacks: usize,
}

/// What one part of a search writes: the space file as it was, the seeds, and the
/// evaluations of its configurations.
#[derive(Debug, Clone, PartialEq, serde::Serialize, Deserialize)]
pub struct ShardFile {
    pub space_path: PathBuf,
    pub space_text: String,
    pub seeds: Vec<u32>,
    pub shard: Shard,
    /// Configurations of the whole search.
    pub configurations: usize,
    entries: Vec<ShardEntry>,
}

impl ShardFile {
    /// The part `shard` of a search of `configurations`, with `evals` of its configurations in order.
    pub fn new(space: &Space, space_text: String, seeds: &[u32], shard: Shard, configurations: usize, evals: &[Evaluation]) -> Self {
        let taken = (0..configurations).filter(|&i| shard.takes(i));
        let entries = taken
            .zip(evals)
            .map(|(configuration, e)| {
                let m = &e.aggregate.metrics;
                ShardEntry {
                    configuration,
                    objective: e.objective.to_string(),
                    feasible: e.feasible,
                    error: e.error.clone(),
                    metrics: [m.cae_p, m.cae_v, m.max_e_p, m.max_e_v, m.mse_p, m.mse_v].map(|x| x.to_string()),
                    fallbacks: e.aggregate.fallbacks,
                }
            })
            .collect();
        Self { space_path: space.path.clone(), space_text, seeds: seeds.to_vec(), shard, configurations, entries }
    }

    /// The evaluations of the whole search from all its parts: each part of the same space
    /// and seeds once, together covering every configuration.
    pub fn merge(parts: &[(PathBuf, ShardFile)]) -> anyhow::Result<Merged> {
        let Some((first_path, first)) = parts.first() else { bail!("no shard files to merge") };
        let space = Space::parse(&first.space_path, &first.space_text).with_context(|| format!("the space file kept in {}", first_path.display()))?;
        let configs = space.configurations()?;
        if configs.len() != first.configurations {
            bail!("{}: {} configurations, but its space gives {}", first_path.display(), first.configurations, configs.len());
        }
        let mut evals: Vec<Option<Evaluation>> = vec![None; configs.len()];
        let mut seen = std::collections::BTreeSet::new();
        for (path, part) in parts {
            let file = path.display();
            if part.space_text != first.space_text || part.space_path != first.space_path {
                bail!("{file}: of another space than {} ({})", first_path.display(), first.space_path.display());
            }
            if part.seeds != first.seeds {
                bail!("{file}: seeds {:?}, but {} has {:?}", part.seeds, first_path.display(), first.seeds);
            }
            if part.shard.count != first.shard.count {
                bail!("{file}: part of {} shards, but {} of {}", part.shard.count, first_path.display(), first.shard.count);
            }
            if !seen.insert(part.shard.index) {
                bail!("{file}: shard {}/{} is given twice", part.shard.index, part.shard.count);
            }
            for e in &part.entries {
                let number =
                    |text: &str| text.parse::<f64>().with_context(|| format!("{file}: configuration {}: `{text}` is not a number", e.configuration + 1));
                let m = e.metrics.iter().map(|t| number(t)).collect::<anyhow::Result<Vec<f64>>>()?;
                let slot = evals.get_mut(e.configuration).filter(|_| part.shard.takes(e.configuration));
                let Some(slot) = slot else {
                    bail!("{file}: configuration {} is not part of shard {}/{}", e.configuration + 1, part.shard.index, part.shard.count)
                };
                if slot.is_some() {
                    bail!("{file}: configuration {} is given twice", e.configuration + 1);
                }
                // A file from elsewhere is data: the objective and the constraints are the
                // space's, judged again on the metrics, whatever the file says of them.
                let aggregate = RunOutcome {
                    metrics: ErrorMetrics { cae_p: m[0], cae_v: m[1], max_e_p: m[2], max_e_v: m[3], mse_p: m[4], mse_v: m[5] },
                    fallbacks: e.fallbacks,
                };
                *slot = Some(match &e.error {
                    Some(error) => Evaluation { aggregate, objective: f64::NAN, feasible: false, error: Some(error.clone()) },
                    None => space.judge_aggregate(aggregate),
                });
            }
        }
        let missing: Vec<String> = (1..=first.shard.count).filter(|k| !seen.contains(k)).map(|k| format!("{k}/{}", first.shard.count)).collect();
        if !missing.is_empty() {
            bail!("shards {} are missing", missing.join(", "));
        }
        let evals = evals
            .into_iter()
            .enumerate()
            .map(|(i, e)| e.with_context(|| format!("configuration {} is in no shard file", i + 1)))
            .collect::<anyhow::Result<_>>()?;
        Ok(Merged { space, seeds: first.seeds.clone(), configs, evals })
    }
}

/// A whole search joined from its parts.
pub struct Merged {
    pub space: Space,
    pub seeds: Vec<u32>,
    pub configs: Vec<Configuration>,
    pub evals: Vec<Evaluation>,
}

/// Configuration indices, best first: feasible before infeasible before failed, then by
/// objective (NaN last), then in search order.
pub fn ranking(evals: &[Evaluation]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..evals.len()).collect();
    let key = |e: &Evaluation| (e.error.is_some(), !e.feasible, if e.objective.is_nan() { f64::INFINITY } else { e.objective });
    order.sort_by(|&a, &b| {
        let (ka, kb) = (key(&evals[a]), key(&evals[b]));
        ka.0.cmp(&kb.0).then(ka.1.cmp(&kb.1)).then(ka.2.total_cmp(&kb.2)).then(a.cmp(&b))
    });
    order
}

fn metric_values(e: &Evaluation) -> Vec<String> {
    let m = &e.aggregate.metrics;
    let mut values: Vec<String> = [m.cae_p, m.cae_v, m.max_e_p, m.max_e_v, m.mse_p, m.mse_v].iter().map(f64::to_string).collect();
    values.push(e.aggregate.fallbacks.to_string());
    values
}

/// Every configuration in rank order, as CSV.
pub fn csv(space: &Space, configs: &[Configuration], evals: &[Evaluation], order: &[usize]) -> anyhow::Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["rank".to_owned(), "configuration".to_owned()];
    header.extend(space.parameters.iter().map(Parameter::name));
    header.extend(["objective", "feasible", "error"].map(String::from));
    header.extend(METRICS.map(String::from));
    w.write_record(&header)?;
    for (rank, &i) in order.iter().enumerate() {
        let e = &evals[i];
        let mut row = vec![(rank + 1).to_string(), (i + 1).to_string()];
        row.extend(configs[i].iter().map(yaml_text));
        row.extend([e.objective.to_string(), e.feasible.to_string(), e.error.clone().unwrap_or_default()]);
        row.extend(metric_values(e));
        w.write_record(&row)?;
    }
    Ok(String::from_utf8(w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?)?)
}

/// The best `top` configurations as a Markdown table.
pub fn table(space: &Space, configs: &[Configuration], evals: &[Evaluation], order: &[usize], top: usize) -> String {
    let mut md = String::from("| rank | # |");
    for p in &space.parameters {
        write!(md, " {} |", p.name()).unwrap();
    }
    md += " objective | feasible | CAE_p [m] | CAE_v [m/s] | max|e_p| [m] | max|e_v| [m/s] | fallbacks |\n|---|---|";
    md += &"---|".repeat(space.parameters.len() + 7);
    md += "\n";
    for (rank, &i) in order.iter().take(top).enumerate() {
        let e = &evals[i];
        write!(md, "| {} | {} |", rank + 1, i + 1).unwrap();
        for v in &configs[i] {
            write!(md, " {} |", yaml_text(v)).unwrap();
        }
        let m = &e.aggregate.metrics;
        let feasible = match &e.error {
            Some(err) => format!("failed: {}", err.lines().next().unwrap_or_default()),
            None => (if e.feasible { "yes" } else { "no" }).to_owned(),
        };
        writeln!(md, " {:.6} | {feasible} | {:.1} | {:.2} | {:.3} | {:.3} | {} |", e.objective, m.cae_p, m.cae_v, m.max_e_p, m.max_e_v, e.aggregate.fallbacks)
            .unwrap();
    }
    md
}

/// A parameter file of `config` ready for the nodes: for each node of the run, the
/// parameters that differ from the defaults (those the base files set and the tuned ones),
/// each with its description, range and, when tuned, what was searched.
pub fn best_param_file(space: &Space, config: &Configuration, eval: &Evaluation, seeds: &[u32]) -> anyhow::Result<String> {
    let mut run = space.run_config(config, None);
    run.add_controller(space.controller);
    // The space may come from a shard file made elsewhere: what its files name is said, not
    // what they hold.
    let named: Vec<String> = run.param_files.iter().map(|p| p.display().to_string()).collect();
    let params =
        run.resolve().map_err(|_| anyhow::anyhow!("the parameter files the space names ({}) are not parameter files of these nodes here", named.join(", ")))?;
    let mut sections: Vec<(NodeParams, NodeParams)> = vec![
        (NodeParams::with_values(SIM_NODE, &params.sim), NodeParams::of::<platoon_plant::SimNodeParams>(SIM_NODE)),
        (NodeParams::with_values(MPC_NODE, &params.mpc), NodeParams::of::<platoon_control::mpc::MpcParams>(MPC_NODE)),
    ];
    if space.controller.learns() {
        sections.push((NodeParams::with_values(LEARNER_NODE, &params.learner), NodeParams::of::<platoon_control::learner::LearnerParams>(LEARNER_NODE)));
    }
    let files = |v: &[PathBuf]| v.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" ");
    let m = &eval.aggregate.metrics;
    let mut out = format!(
        "# The best configuration found by `platoon tune {}` ({} controller, seeds {seeds:?}):\n\
         #   objective {} = {}; constraints: {}\n\
         #   CAE_p {:.1} m, CAE_v {:.2} m/s, max|e_p| {:.3} m, max|e_v| {:.3} m/s, fallbacks {}\n\
         # The parameters that differ from the defaults: the base files' ({}) and the tuned ones.\n\
         # Run it (scenario files after it):\n\
         #   platoon run --params THIS_FILE{} --controller {}\n",
        space.path.display(),
        space.controller.label,
        space.objective.text,
        eval.objective,
        if space.constraints.is_empty() { "none".to_owned() } else { space.constraints.iter().map(|c| c.text.clone()).collect::<Vec<_>>().join(", ") },
        m.cae_p,
        m.cae_v,
        m.max_e_p,
        m.max_e_v,
        eval.aggregate.fallbacks,
        if space.base.is_empty() { "none".to_owned() } else { files(&space.base) },
        space.scenarios.first().map_or(String::new(), |s| format!(" --params {}", s.display())),
        space.controller.name,
    );
    for (values, defaults) in &sections {
        let default_of: std::collections::HashMap<String, &Value> = defaults.leaves().into_iter().collect();
        let changed: Vec<String> = values.leaves().into_iter().filter(|(k, v)| default_of.get(k) != Some(v)).map(|(k, _)| k).collect();
        if changed.is_empty() {
            continue;
        }
        let tuned =
            |key: &str| space.parameters.iter().find(|p| p.node == values.node && p.key == key).map(|p| format!("Tuned over {}.", p.dimension.describe()));
        out += &values.section(|k| changed.iter().any(|c| c == k), tuned);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space(text: &str) -> anyhow::Result<Space> {
        Space::parse(Path::new("space.yaml"), text)
    }

    #[test]
    fn a_grid_visits_every_combination_with_the_last_parameter_fastest() {
        let s = space(
            "parameters:\n  platoon_mpc_node.horizon: [5, 10]\n  platoon_mpc_node.weights.speed: {min: 1, max: 100, steps: 3, log: true}\nobjective: cae_p\n",
        )
        .unwrap();
        let configs = s.configurations().unwrap();
        let text: Vec<String> = configs.iter().map(|c| s.summary(c)).collect();
        assert_eq!(text.len(), 6);
        assert_eq!(text[0], "platoon_mpc_node.horizon=5, platoon_mpc_node.weights.speed=1.0");
        assert_eq!(text[1], "platoon_mpc_node.horizon=5, platoon_mpc_node.weights.speed=10.0");
        assert_eq!(text[5], "platoon_mpc_node.horizon=10, platoon_mpc_node.weights.speed=100.0");
    }

    #[test]
    fn a_latin_hypercube_draws_each_stratum_of_each_parameter_once() {
        let text = "search: {method: lhs, budget: 8, seed: 3}\nparameters:\n  platoon_mpc_node.weights.speed: {min: 0, max: 8}\n  residual_learner_node.retrain_every_steps: {min: 1, max: 8, integer: true}\nobjective: cae_p\n";
        let configs = space(text).unwrap().configurations().unwrap();
        assert_eq!(configs, space(text).unwrap().configurations().unwrap(), "seeded");
        let mut strata: Vec<u64> = configs.iter().map(|c| c[0].as_f64().unwrap().floor() as u64).collect();
        strata.sort();
        assert_eq!(strata, (0..8).collect::<Vec<_>>());
        let mut whole: Vec<i64> = configs.iter().map(|c| c[1].as_i64().unwrap()).collect();
        whole.sort();
        assert_eq!(whole, (1..=8).collect::<Vec<_>>());
        let other = space(&text.replace("seed: 3", "seed: 4")).unwrap().configurations().unwrap();
        assert_ne!(configs, other);
    }

    #[test]
    fn random_draws_stay_in_their_ranges() {
        let s = space("search: {method: random, budget: 200}\nparameters:\n  residual_learner_node.net.learning_rate: {min: 1e-4, max: 1e-2, log: true}\n  platoon_mpc_node.control_change_cost: [sum_of_squares, square_of_sum]\nobjective: cae_p\n").unwrap();
        let configs = s.configurations().unwrap();
        assert!(configs.iter().all(|c| (1e-4..=1e-2).contains(&c[0].as_f64().unwrap())));
        let below = configs.iter().filter(|c| c[0].as_f64().unwrap() < 1e-3).count();
        assert!((60..140).contains(&below), "log-uniform: about half below the geometric middle, got {below}");
        assert!(configs.iter().any(|c| c[1].as_str() == Some("square_of_sum")) && configs.iter().any(|c| c[1].as_str() == Some("sum_of_squares")));
    }

    #[test]
    fn bad_space_files_name_the_key_and_what_is_wrong() {
        let err = |text: &str| format!("{:#}", space(text).unwrap_err());
        let e = err("parameters:\n  mpc.horizon: [5]\nobjective: cae_p\n");
        assert!(e.contains("parameters.mpc.horizon") && e.contains("platoon_mpc_node"), "{e}");
        let e = err("parameters:\n  platoon_mpc_node.horizon: {min: 10, max: 5}\nobjective: cae_p\n");
        assert!(e.contains("min = 10 and max = 5"), "{e}");
        let e = err("parameters:\n  platoon_mpc_node.horizon: {min: 1, max: 5, stepz: 2}\nobjective: cae_p\n");
        assert!(e.contains("stepz"), "{e}");
        let e = err("parameters:\n  platoon_mpc_node.horizon: [5]\nobjective: cae_p + speed\n");
        assert!(e.contains("objective") && e.contains("unknown name `speed`"), "{e}");
        let e = err("parameters:\n  platoon_mpc_node.horizon: [5]\nobjective: cae_p\nconstraints: [max_e_p * 2]\n");
        assert!(e.contains("constraints[0]") && e.contains("true or false"), "{e}");
        let e = err("search: {method: lhs}\nparameters:\n  platoon_mpc_node.horizon: [5]\nobjective: cae_p\n");
        assert!(e.contains("search.budget"), "{e}");
        let e = format!(
            "{:#}",
            space("search: {method: grid}\nparameters:\n  platoon_mpc_node.horizon: {min: 2, max: 9}\nobjective: cae_p\n")
                .unwrap()
                .configurations()
                .unwrap_err()
        );
        assert!(e.contains("a grid needs a list or a range with steps"), "{e}");
        let e = err("parameters:\n  platoon_mpc_node.horizon: [5]\nobjective: cae_p\nseeds: 3\n");
        assert!(e.contains("seeds") && e.contains("line 4"), "{e}");
    }

    #[test]
    fn ranking_puts_feasible_then_infeasible_then_failed_and_keeps_ties_in_order() {
        let e = |objective: f64, feasible: bool, error: bool| Evaluation {
            aggregate: RunOutcome::default(),
            objective,
            feasible,
            error: error.then(|| "x".into()),
        };
        let evals = [e(3.0, true, false), e(1.0, false, false), e(f64::NAN, false, true), e(2.0, true, false), e(f64::NAN, true, false), e(2.0, true, false)];
        assert_eq!(ranking(&evals), vec![3, 5, 0, 4, 1, 2]);
    }
}
