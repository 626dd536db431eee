//! Reference scenarios: speed profiles from CSV files or from the IDM generator, turned into
//! reference positions, speeds and accelerations for the leader and every follower.

use std::path::{Path, PathBuf};

use param_schema::RangeError;
use platoon_msgs::{Header, PlatoonReference, VehicleReference};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Reference trajectory of one vehicle, one entry per control step.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Track {
    pub position_m: Vec<f64>,
    pub speed_mps: Vec<f64>,
    pub acceleration_mps2: Vec<f64>,
}

impl Track {
    /// Position, speed and acceleration at step `k`, which the track must reach.
    pub fn at(&self, k: usize) -> crate::vehicle::VehicleKinematics {
        crate::vehicle::VehicleKinematics { position_m: self.position_m[k], speed_mps: self.speed_mps[k], acceleration_mps2: self.acceleration_mps2[k] }
    }
}

/// The reference of a whole platoon: the leader (not controlled) and the followers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// Where it came from (file path or generator), for messages.
    pub source: String,
    /// Control period [s].
    pub dt_s: f64,
    pub leader: Track,
    pub followers: Vec<Track>,
    /// What the vehicles drive on, for the gaps between them.
    #[serde(default)]
    pub road: Road,
}

/// Where the vehicles drive and how long they are: what a gap to the vehicle ahead is, and
/// when two vehicles touch.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Road {
    /// Length of the closed track the platoon drives around (the robots' ring) [m]: ahead
    /// of the first follower is then the last one, a lap on, and the leader is a reference
    /// only. `None`: an open road, where the leader is ahead of the first follower.
    pub ring_length_m: Option<f64>,
    /// Length of a vehicle [m]: positions are fronts, so a follower whose front is this
    /// close to the front ahead touches it. 0 for point masses, as the paper's.
    pub vehicle_length_m: f64,
}

impl Road {
    /// The road of a reference message (`ring_length_m` 0: an open road); `None` where a
    /// length is negative or not a number.
    pub fn of_reference(reference: &PlatoonReference) -> Option<Self> {
        let (ring, vehicle) = (reference.ring_length_m, reference.vehicle_length_m);
        let length = |x: f64| x.is_finite() && x >= 0.0;
        (length(ring) && length(vehicle)).then_some(Self { ring_length_m: (ring > 0.0).then_some(ring), vehicle_length_m: vehicle })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "reference `{}`: no such file in the working folder{}; the paper's sample trajectories are in its public repository, {PAPER_REPOSITORY} (folder data/): point --data DIR or {DATA_ENV} at the folder that holds them",
        param_schema::shown(.name),
        .data.as_ref().map_or_else(|| format!(" ({DATA_ENV} is not set)"), |d| format!(" nor in {DATA_ENV}={}", d.display()))
    )]
    NotFound { name: String, data: Option<PathBuf> },
    #[error("{path}: line {line}: {message}")]
    Csv { path: PathBuf, line: u64, message: String },
    #[error("{path}: header must be `Time,Speed_1,...` (or `Speed1,...`) with a leader and at least one follower, found `{}`", param_schema::shown(.header))]
    Header { path: PathBuf, header: String },
    #[error("{path}: no column `{}` in the header `{}`", param_schema::shown(.column), param_schema::shown(.header))]
    Column { path: PathBuf, column: String, header: String },
    #[error("{path}: line {line}, column `{column}`: speed {value} m/s is below 0: the leader does not reverse")]
    Reversing { path: PathBuf, line: u64, column: String, value: f64 },
    #[error("{path}: {rows} rows of the leader's speed at steps of {dt_s} s, at most {MAX_ROWS}")]
    TooLong { path: PathBuf, rows: f64, dt_s: f64 },
    #[error("{path}: line {line}, column `{column}`: value `{}` is not a finite number", param_schema::shown(.value))]
    Value { path: PathBuf, line: u64, column: String, value: String },
    #[error("{path}: line {line}: time step {dt_s} s differs from the first step {first_dt_s} s (the control period must be constant)")]
    TimeStep { path: PathBuf, line: u64, dt_s: f64, first_dt_s: f64 },
    #[error("{path}: line {line}: time {time_s} s does not follow {previous_s} s: the Time column must increase")]
    TimeOrder { path: PathBuf, line: u64, time_s: f64, previous_s: f64 },
    #[error("{path}: the time step {dt_s:e} s is outside [{MIN_DT_S}, {MAX_DT_S}] s")]
    Period { path: PathBuf, dt_s: f64 },
    #[error("{source_name}: {rows} rows, at least {needed} needed")]
    TooShort { source_name: String, rows: usize, needed: usize },
    #[error("{source_name}: infeasible reference: vehicle {ahead} and vehicle {behind} overlap at step {step} (t = {time_s:.1} s, gap {gap_m:.3} m); change the initial gaps or the speed profiles")]
    Overlap { source_name: String, ahead: usize, behind: usize, step: usize, time_s: f64, gap_m: f64 },
    #[error(transparent)]
    Parameter(#[from] RangeError),
}

/// Where a reference gap leaves the MPC's gap constraint `[d_min, d_max]`: the MPC cannot
/// follow such a reference exactly, so it is reported before the run.
#[derive(Debug, Clone, PartialEq)]
pub struct GapWarning {
    pub ahead: usize,
    pub behind: usize,
    pub step: usize,
    pub gap_m: f64,
}

impl std::fmt::Display for GapWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "reference gap between vehicle {} and {} is {:.3} m at step {}, outside the MPC's gap bounds", self.ahead, self.behind, self.gap_m, self.step)
    }
}

impl Scenario {
    /// Builds a scenario from speed profiles (`speeds[0]` is the leader): positions by the
    /// trapezoid rule from `initial_positions_m`, accelerations by forward difference with
    /// the last one 0, as the reference implementation does.
    pub fn from_speeds(source: String, dt_s: f64, speeds: Vec<Vec<f64>>, initial_positions_m: &[f64]) -> Result<Self, ScenarioError> {
        if initial_positions_m.len() != speeds.len() {
            return Err(RangeError {
                key: "initial_positions_m".into(),
                value: format!("{initial_positions_m:?}"),
                allowed: "one position per vehicle of the scenario (leader first)".into(),
            }
            .into());
        }
        let mut tracks: Vec<Track> = speeds.into_iter().zip(initial_positions_m).map(|(v, &p0)| track_from_speed(v, p0, dt_s)).collect();
        let leader = tracks.remove(0);
        Ok(Self { source, dt_s, leader, followers: tracks, road: Road::default() })
    }

    /// The reference message of steps `step .. step + preview_steps` (which must exist).
    pub fn reference(&self, step: u64, preview_steps: usize, header: Header) -> PlatoonReference {
        let k = step as usize;
        let window = k..k + preview_steps;
        let slice = |id: u32, t: &Track| VehicleReference {
            id,
            position_m: t.position_m[window.clone()].to_vec(),
            speed_mps: t.speed_mps[window.clone()].to_vec(),
            acceleration_mps2: t.acceleration_mps2[window.clone()].to_vec(),
        };
        PlatoonReference {
            header,
            step,
            dt_s: self.dt_s,
            leader: slice(0, &self.leader),
            followers: self.followers.iter().enumerate().map(|(i, t)| slice(i as u32 + 1, t)).collect(),
            ring_length_m: self.road.ring_length_m.unwrap_or(0.0),
            vehicle_length_m: self.road.vehicle_length_m,
        }
    }

    /// Number of reference rows.
    pub fn len(&self) -> usize {
        self.leader.speed_mps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Refuses overlapping vehicles; returns where reference gaps leave `[d_min, d_max]`.
    pub fn check_gaps(&self, d_min_m: f64, d_max_m: f64) -> Result<Vec<GapWarning>, ScenarioError> {
        let mut warnings = Vec::new();
        let all: Vec<&Track> = std::iter::once(&self.leader).chain(&self.followers).collect();
        for (i, pair) in all.windows(2).enumerate() {
            for k in 0..self.len() {
                let gap = pair[0].position_m[k] - pair[1].position_m[k];
                if gap <= 0.0 {
                    return Err(ScenarioError::Overlap {
                        source_name: self.source.clone(),
                        ahead: i,
                        behind: i + 1,
                        step: k,
                        time_s: k as f64 * self.dt_s,
                        gap_m: gap,
                    });
                }
                if (gap < d_min_m || gap > d_max_m) && warnings.len() < 1000 {
                    warnings.push(GapWarning { ahead: i, behind: i + 1, step: k, gap_m: gap });
                }
            }
        }
        Ok(warnings)
    }

    /// Where a follower's reference speed leaves `[v_min, v_max]`, which the MPC can then not
    /// follow: one line per such follower (its steps outside, the first with its speed).
    pub fn speeds_outside(&self, v_min_mps: f64, v_max_mps: f64) -> Vec<String> {
        self.outside("speed", "m/s", |t| &t.speed_mps, v_min_mps, v_max_mps)
    }

    /// Where a follower's reference acceleration (the speed's change to the next step) leaves
    /// `[a_min, a_max]`, the MPC's comfort limits: one line per such follower, as
    /// [`Scenario::speeds_outside`].
    pub fn accelerations_outside(&self, a_min_mps2: f64, a_max_mps2: f64) -> Vec<String> {
        self.outside("acceleration", "m/s^2", |t| &t.acceleration_mps2, a_min_mps2, a_max_mps2)
    }

    fn outside(&self, what: &str, unit: &str, values: impl Fn(&Track) -> &[f64], low: f64, high: f64) -> Vec<String> {
        self.followers
            .iter()
            .enumerate()
            .filter_map(|(i, t)| {
                let outside: Vec<(usize, f64)> = values(t).iter().copied().enumerate().filter(|(_, x)| *x < low || *x > high).collect();
                let &(first, value) = outside.first()?;
                Some(format!(
                    "vehicle {}: reference {what} outside [{low}, {high}] {unit} at {} of {} steps (first at step {first}: {value:.2} {unit})",
                    i + 1,
                    outside.len(),
                    self.len()
                ))
            })
            .collect()
    }
}

fn track_from_speed(speed_mps: Vec<f64>, p0: f64, dt_s: f64) -> Track {
    let n = speed_mps.len();
    let mut position_m = Vec::with_capacity(n);
    let mut p = p0;
    position_m.push(p);
    for w in speed_mps.windows(2) {
        p += dt_s * (w[0] + w[1]) / 2.0;
        position_m.push(p);
    }
    let mut acceleration_mps2: Vec<f64> = speed_mps.windows(2).map(|w| (w[1] - w[0]) / dt_s).collect();
    acceleration_mps2.push(0.0);
    Track { position_m, speed_mps, acceleration_mps2 }
}

/// Initial positions `[I*gap, (I-1)*gap, ..., 0]` for a leader and `followers` vehicles.
pub fn evenly_spaced(followers: usize, gap_m: f64) -> Vec<f64> {
    (0..=followers).rev().map(|i| i as f64 * gap_m).collect()
}

/// The control periods a reference may have [s]: below a millisecond no step of the
/// pipeline keeps up (and the MPC's model degenerates); above 10 s the MPC refuses it.
pub const MIN_DT_S: f64 = 1e-3;
/// Most rows a leader profile is sampled at (a built-in manoeuvre or a leader's CSV): a
/// million rows of five vehicles are 40 MB of reference.
pub const MAX_ROWS: usize = 1_000_000;
pub const MAX_DT_S: f64 = 10.0;

/// Speed profiles of a reference CSV in the sample format: `Time,Speed_1,...,Speed_n`
/// (`Speed1,...` also accepted), speeds in m/s, a constant time step.
/// Returns the time step [s] and the speed columns (leader first).
/// The environment variable naming the folder of reference files (the paper's
/// trajectories), which relative `reference_csv` names are also looked up in.
pub const DATA_ENV: &str = "PLATOON_DATA";

/// Where the paper's code and sample trajectories are published.
pub const PAPER_REPOSITORY: &str = "https://github.com/CATS-Lab/AV-Control-PERL_Platooning";

/// The reference file `name` names: itself where it is absolute or exists from the working
/// folder, else the file of that name in the data folder ([`DATA_ENV`]).
pub fn find_reference(name: &str) -> Result<PathBuf, ScenarioError> {
    let path = Path::new(name);
    if path.is_absolute() || path.exists() {
        return Ok(path.to_owned());
    }
    let data = std::env::var_os(DATA_ENV).filter(|d| !d.is_empty()).map(PathBuf::from);
    match data.as_ref().map(|d| d.join(path)).filter(|p| p.exists()) {
        Some(found) => Ok(found),
        None => Err(ScenarioError::NotFound { name: name.to_owned(), data }),
    }
}

pub fn read_speed_csv(path: &Path) -> Result<(f64, Vec<Vec<f64>>), ScenarioError> {
    let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io { path: path.to_owned(), source })?;
    parse_speed_csv(path, &text)
}

pub fn parse_speed_csv(path: &Path, text: &str) -> Result<(f64, Vec<Vec<f64>>), ScenarioError> {
    let csv_err = |e: csv::Error| ScenarioError::Csv { path: path.to_owned(), line: e.position().map_or(0, |p| p.line()), message: e.to_string() };
    let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let header: Vec<String> = reader.headers().map_err(csv_err)?.iter().map(str::to_owned).collect();
    let speed_index = |h: &str| {
        let rest = h.strip_prefix("Speed")?;
        rest.strip_prefix('_').unwrap_or(rest).parse::<usize>().ok()
    };
    let ok = header.len() >= 3 && header[0] == "Time" && header[1..].iter().enumerate().all(|(i, h)| speed_index(h) == Some(i + 1));
    if !ok {
        return Err(ScenarioError::Header { path: path.to_owned(), header: header.join(",") });
    }
    let mut times = Vec::new();
    let mut speeds = vec![Vec::new(); header.len() - 1];
    for record in reader.records() {
        let record = record.map_err(csv_err)?;
        let line = record.position().map_or(0, |p| p.line());
        for (j, field) in record.iter().enumerate() {
            let value: f64 = field.parse().ok().filter(|v: &f64| v.is_finite()).ok_or_else(|| ScenarioError::Value {
                path: path.to_owned(),
                line,
                column: header[j].clone(),
                value: field.to_owned(),
            })?;
            if j == 0 {
                times.push((line, value));
            } else {
                speeds[j - 1].push(value);
            }
        }
    }
    if times.len() < 2 {
        return Err(ScenarioError::TooShort { source_name: path.display().to_string(), rows: times.len(), needed: 2 });
    }
    if let Some(w) = times.windows(2).find(|w| w[1].1 <= w[0].1) {
        return Err(ScenarioError::TimeOrder { path: path.to_owned(), line: w[1].0, time_s: w[1].1, previous_s: w[0].1 });
    }
    let first_dt_s = times[1].1 - times[0].1;
    if !(MIN_DT_S..=MAX_DT_S).contains(&first_dt_s) {
        return Err(ScenarioError::Period { path: path.to_owned(), dt_s: first_dt_s });
    }
    for w in times.windows(2) {
        let dt_s = w[1].1 - w[0].1;
        // The sample files write times such as 0.30000000000000004: allow rounding noise.
        let consistent = first_dt_s > 0.0 && (dt_s - first_dt_s).abs() <= 1e-6 * first_dt_s.max(1.0);
        if !consistent {
            return Err(ScenarioError::TimeStep { path: path.to_owned(), line: w[1].0, dt_s, first_dt_s });
        }
    }
    // Sample times are written with rounding noise; the nominal period is what was meant.
    let dt_s = (first_dt_s * 1e6).round() / 1e6;
    Ok((dt_s, speeds))
}

/// The leader's speed [m/s] of a CSV file of any columns, from the columns headed
/// `time_column` [s] and `speed_column` [m/s]: its first row at 0 s, sampled every `dt_s`
/// [s] by linear interpolation up to its last row. Times must increase; the rows need not
/// be evenly spaced (real recordings drop samples).
pub fn read_leader_csv(path: &Path, time_column: &str, speed_column: &str, dt_s: f64) -> Result<Vec<f64>, ScenarioError> {
    let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io { path: path.to_owned(), source })?;
    let csv_err = |e: csv::Error| ScenarioError::Csv { path: path.to_owned(), line: e.position().map_or(0, |p| p.line()), message: e.to_string() };
    let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let header: Vec<String> = reader.headers().map_err(csv_err)?.iter().map(str::to_owned).collect();
    let column = |name: &str| {
        header.iter().position(|h| h == name).ok_or_else(|| ScenarioError::Column { path: path.to_owned(), column: name.to_owned(), header: header.join(",") })
    };
    let (time_at, speed_at) = (column(time_column)?, column(speed_column)?);
    let mut rows: Vec<(f64, f64)> = Vec::new();
    for record in reader.records() {
        let record = record.map_err(csv_err)?;
        let line = record.position().map_or(0, |p| p.line());
        let value = |at: usize| {
            let field = record.get(at).unwrap_or("");
            field.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| ScenarioError::Value {
                path: path.to_owned(),
                line,
                column: header[at].clone(),
                value: field.to_owned(),
            })
        };
        let (time_s, speed_mps) = (value(time_at)?, value(speed_at)?);
        if speed_mps < 0.0 {
            return Err(ScenarioError::Reversing { path: path.to_owned(), line, column: header[speed_at].clone(), value: speed_mps });
        }
        if let Some(&(previous_s, _)) = rows.last() {
            if time_s <= previous_s {
                return Err(ScenarioError::TimeOrder { path: path.to_owned(), line, time_s, previous_s });
            }
        }
        rows.push((time_s, speed_mps));
    }
    if rows.len() < 2 {
        return Err(ScenarioError::TooShort { source_name: path.display().to_string(), rows: rows.len(), needed: 2 });
    }
    let (t0, t_last) = (rows[0].0, rows[rows.len() - 1].0);
    // The rounding noise of written times (0.30000000000000004) must not drop the last row.
    let steps = ((t_last - t0) / dt_s * (1.0 + 1e-9)).floor();
    if steps + 1.0 > MAX_ROWS as f64 {
        return Err(ScenarioError::TooLong { path: path.to_owned(), rows: steps + 1.0, dt_s });
    }
    let mut row = 0;
    Ok((0..=steps as usize)
        .map(|k| {
            let t = (t0 + k as f64 * dt_s).min(t_last);
            while rows[row + 1].0 < t {
                row += 1;
            }
            let ((ta, va), (tb, vb)) = (rows[row], rows[row + 1]);
            va + (vb - va) * (t - ta) / (tb - ta)
        })
        .collect())
}

/// Parameters of the IDM reference generator (equations 30-31, Table 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct IdmParams {
    /// Desired speed v0.
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s"))]
    pub desired_speed_mps: f64,
    /// Safety time headway T.
    #[schemars(extend("x-unit" = "s"))]
    pub time_headway_s: f64,
    /// Maximum acceleration a_max.
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub max_acceleration_mps2: f64,
    /// Desired deceleration b.
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub desired_deceleration_mps2: f64,
    /// Acceleration exponent delta.
    pub exponent: f64,
    /// Jam distance s0.
    #[schemars(extend("x-unit" = "m"))]
    pub jam_distance_m: f64,
    /// Jam distance s1.
    #[schemars(extend("x-unit" = "m"))]
    pub jam_distance_1_m: f64,
    /// Number of vehicles, leader included.
    #[schemars(range(min = 2))]
    pub vehicles: usize,
    /// Number of rows generated (a million rows are 28 hours at 0.1 s).
    #[schemars(range(min = 2, max = 1_000_000))]
    pub rows: usize,
    /// Control period (as a reference file's, [`MIN_DT_S`, `MAX_DT_S`]).
    #[schemars(range(min = 0.001, max = 10.0), extend("x-unit" = "s"))]
    pub dt_s: f64,
    /// Leader speed `base + amplitude * sin(frequency * k)`: base.
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s"))]
    pub leader_base_speed_mps: f64,
    /// Leader speed amplitude.
    #[schemars(extend("x-unit" = "m/s"))]
    pub leader_amplitude_mps: f64,
    /// Leader speed frequency per step.
    #[schemars(extend("x-unit" = "rad/step"))]
    pub leader_frequency_per_step: f64,
}

impl Default for IdmParams {
    fn default() -> Self {
        Self {
            desired_speed_mps: 33.3,
            time_headway_s: 1.6,
            max_acceleration_mps2: 0.73,
            desired_deceleration_mps2: 1.67,
            exponent: 4.0,
            jam_distance_m: 2.0,
            jam_distance_1_m: 0.0,
            vehicles: 5,
            rows: 301,
            dt_s: 0.1,
            leader_base_speed_mps: 20.0,
            leader_amplitude_mps: 5.0,
            leader_frequency_per_step: 0.02,
        }
    }
}

/// Speed profiles from the IDM: every vehicle starts at the leader's base speed with the
/// IDM's desired gap `s*(v, 0)`; speeds advance by explicit Euler, positions by the trapezoid
/// rule. This reproduces the sample files `IDM_trajectory_1.csv` (T = 1.6 s) and `_2`
/// (T = 2.0 s) to their two decimals.
pub fn idm_speeds(p: &IdmParams) -> Result<Vec<Vec<f64>>, ScenarioError> {
    param_schema::check(p).map_err(|e| RangeError { key: format!("idm.{}", e.key), ..e })?;
    let leader_speed = |k: usize| p.leader_base_speed_mps + p.leader_amplitude_mps * (p.leader_frequency_per_step * k as f64).sin();
    let v_start = p.leader_base_speed_mps;
    let desired_gap = |v: f64, dv: f64| {
        p.jam_distance_m
            + p.jam_distance_1_m * (v / p.desired_speed_mps).sqrt()
            + p.time_headway_s * v
            + v * dv / (2.0 * (p.max_acceleration_mps2 * p.desired_deceleration_mps2).sqrt())
    };
    let gap0 = desired_gap(v_start, 0.0);
    let mut x: Vec<f64> = (0..p.vehicles).map(|i| -(i as f64) * gap0).collect();
    let mut v = vec![v_start; p.vehicles];
    let mut out = vec![Vec::with_capacity(p.rows); p.vehicles];
    for k in 0..p.rows {
        for (col, &vi) in out.iter_mut().zip(&v) {
            col.push(vi);
        }
        let mut new_v = v.clone();
        new_v[0] = leader_speed(k + 1);
        for i in 1..p.vehicles {
            let s = x[i - 1] - x[i];
            let accel = p.max_acceleration_mps2 * (1.0 - (v[i] / p.desired_speed_mps).powf(p.exponent) - (desired_gap(v[i], v[i] - v[i - 1]) / s).powi(2));
            new_v[i] = v[i] + accel * p.dt_s;
        }
        for i in 0..p.vehicles {
            x[i] += (v[i] + new_v[i]) / 2.0 * p.dt_s;
        }
        v = new_v;
    }
    Ok(out)
}
