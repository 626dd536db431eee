//! Built-in leader manoeuvres, the ones the platooning literature drives (Plexe's defaults
//! where it has them), and the followers' references from a spacing policy: the leader's
//! speed over time is all that is given, the followers' references follow from the gap
//! each should keep.

use param_schema::RangeError;
use schemars::JsonSchema;

use crate::scenario::{self, ScenarioError};
use serde::{Deserialize, Serialize};

/// What the leader does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// No manoeuvre: the reference is the IDM generator's, or `reference_csv`.
    #[default]
    None,
    /// `speed + amplitude sin(2 pi frequency (t - start))` from `start_s` on (Plexe's
    /// default: 100 km/h, 10 km/h, 0.2 Hz).
    Sinusoid,
    /// Braking at `deceleration` from `start_s` to `target_speed`, and staying there.
    Braking,
    /// Braking at `deceleration` to a stop, standing `stop_s`, then back to `speed` at
    /// `acceleration`.
    StopAndGo,
    /// `speed`, and `speed + step` from `start_s` on (a step, no ramp).
    SpeedStep,
    /// An emergency stop: braking from `start_s` to a stop at the plant's physical limit
    /// (`sim.braking_limit_mps2`, the hardest any vehicle of the platoon brakes), and
    /// standing.
    Emergency,
    /// The leader's speed from `leader_csv` (real data such as the OpenACC database), its
    /// first row at 0 s, sampled every `dt_s` by linear interpolation up to its last row
    /// (`duration_s`, `speed_mps` and `start_s` do not apply).
    LeaderCsv,
}

/// The gap each follower's reference keeps to the vehicle ahead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// `distance_m`, whatever the speed (the paper's references).
    #[default]
    ConstantDistance,
    /// `standstill_m + time_headway_s * v`, the follower's own speed v.
    TimeHeadway,
}

/// The spacing policy of the followers' references.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SpacingParams {
    /// `constant_distance` or `time_headway`.
    pub policy: Policy,
    /// The gap of `constant_distance`.
    #[schemars(range(max = 1000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub distance_m: f64,
    /// The gap of `time_headway` at a standstill, d0.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub standstill_m: f64,
    /// The time headway h of `time_headway`.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub time_headway_s: f64,
}

impl Default for SpacingParams {
    fn default() -> Self {
        Self { policy: Policy::ConstantDistance, distance_m: 20.0, standstill_m: 5.0, time_headway_s: 1.0 }
    }
}

/// A leader manoeuvre and the platoon behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ManoeuvreParams {
    /// `none` (the IDM generator or `reference_csv`), `sinusoid`, `braking`, `stop_and_go`,
    /// `speed_step`, `emergency` or `leader_csv`.
    pub profile: Profile,
    /// Followers behind the leader.
    #[schemars(range(min = 1, max = 1000))]
    pub followers: usize,
    /// Length of the reference.
    #[schemars(range(max = 100000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub duration_s: f64,
    /// Control period.
    #[schemars(range(min = 0.001, max = 10.0), extend("x-unit" = "s"))]
    pub dt_s: f64,
    /// The leader's speed before the manoeuvre, the sinusoid's mean (100 km/h).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub speed_mps: f64,
    /// When the manoeuvre begins.
    #[schemars(range(min = 0.0, max = 100000.0), extend("x-unit" = "s"))]
    pub start_s: f64,
    /// `sinusoid`: amplitude (10 km/h; at most `speed_mps`: the leader does not reverse).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub amplitude_mps: f64,
    /// `sinusoid`: frequency.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "Hz"))]
    pub frequency_hz: f64,
    /// `braking` and `stop_and_go`: deceleration, positive.
    #[schemars(range(max = 20.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub deceleration_mps2: f64,
    /// `braking`: the speed braked to (18 km/h; below `speed_mps`).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub target_speed_mps: f64,
    /// `stop_and_go`: time at a standstill.
    #[schemars(range(min = 0.0, max = 100000.0), extend("x-unit" = "s"))]
    pub stop_s: f64,
    /// `stop_and_go`: acceleration back to `speed_mps`.
    #[schemars(range(max = 20.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub acceleration_mps2: f64,
    /// `speed_step`: the change of speed at `start_s` (10 km/h; `speed_mps + step_mps` at
    /// least 0).
    #[schemars(range(min = -100.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub step_mps: f64,
    /// `leader_csv`: the file (found as `reference_csv` is: from the working folder, else in
    /// the data folder).
    pub leader_csv: String,
    /// `leader_csv`: the header of the time column [s].
    pub time_column: String,
    /// `leader_csv`: the header of the leader's speed column [m/s].
    pub speed_column: String,
    pub spacing: SpacingParams,
}

impl Default for ManoeuvreParams {
    fn default() -> Self {
        Self {
            profile: Profile::None,
            followers: 4,
            duration_s: 60.0,
            dt_s: 0.1,
            speed_mps: 100.0 / 3.6,
            start_s: 5.0,
            amplitude_mps: 10.0 / 3.6,
            frequency_hz: 0.2,
            deceleration_mps2: 8.0,
            target_speed_mps: 18.0 / 3.6,
            stop_s: 5.0,
            acceleration_mps2: 1.5,
            step_mps: 10.0 / 3.6,
            leader_csv: String::new(),
            time_column: "Time".into(),
            speed_column: "Speed_1".into(),
            spacing: SpacingParams::default(),
        }
    }
}

impl ManoeuvreParams {
    /// The leader's speed at `t_s` [m/s] of a built-in profile; `emergency` brakes at
    /// `braking_limit_mps2` (positive).
    fn leader_speed_mps(&self, t_s: f64, braking_limit_mps2: f64) -> f64 {
        let since = t_s - self.start_s;
        if since < 0.0 {
            return self.speed_mps;
        }
        match self.profile {
            Profile::None | Profile::LeaderCsv => self.speed_mps,
            Profile::Sinusoid => self.speed_mps + self.amplitude_mps * (2.0 * std::f64::consts::PI * self.frequency_hz * since).sin(),
            Profile::Braking => (self.speed_mps - self.deceleration_mps2 * since).max(self.target_speed_mps),
            Profile::StopAndGo => {
                let stopped_at = self.speed_mps / self.deceleration_mps2;
                let going_at = stopped_at + self.stop_s;
                if since < stopped_at {
                    self.speed_mps - self.deceleration_mps2 * since
                } else if since < going_at {
                    0.0
                } else {
                    (self.acceleration_mps2 * (since - going_at)).min(self.speed_mps)
                }
            }
            Profile::SpeedStep => self.speed_mps + self.step_mps,
            Profile::Emergency => (self.speed_mps - braking_limit_mps2 * since).max(0.0),
        }
    }

    fn check(&self) -> Result<(), RangeError> {
        param_schema::check(self).map_err(|e| RangeError { key: format!("manoeuvre.{}", e.key), ..e })?;
        let refuse =
            |key: &str, value: f64, allowed: &str| Err(RangeError { key: format!("manoeuvre.{key}"), value: value.to_string(), allowed: allowed.into() });
        match self.profile {
            Profile::Sinusoid if self.amplitude_mps > self.speed_mps => {
                refuse("amplitude_mps", self.amplitude_mps, "at most manoeuvre.speed_mps: the leader does not reverse")
            }
            Profile::Braking if self.target_speed_mps >= self.speed_mps => refuse("target_speed_mps", self.target_speed_mps, "below manoeuvre.speed_mps"),
            Profile::SpeedStep if self.speed_mps + self.step_mps < 0.0 => {
                refuse("step_mps", self.step_mps, "at least -manoeuvre.speed_mps: the leader does not reverse")
            }
            Profile::LeaderCsv if self.leader_csv.is_empty() => Err(RangeError {
                key: "manoeuvre.leader_csv".into(),
                value: "\"\"".into(),
                allowed: "a CSV file of the leader's time and speed for the profile leader_csv".into(),
            }),
            _ => Ok(()),
        }
    }

    /// The speed profiles, the leader's first, and every vehicle's initial position (the
    /// last follower at 0 m), for [`crate::scenario::Scenario::from_speeds`]; `emergency`
    /// brakes at `braking_limit_mps2` (positive), `leader_csv` reads its file.
    pub fn speeds(&self, braking_limit_mps2: f64) -> Result<(Vec<Vec<f64>>, Vec<f64>), ScenarioError> {
        self.check()?;
        let leader = if self.profile == Profile::LeaderCsv {
            let path = scenario::find_reference(&self.leader_csv)?;
            scenario::read_leader_csv(&path, &self.time_column, &self.speed_column, self.dt_s).map_err(|e| match e {
                // Name the parameter that names the missing column.
                ScenarioError::Column { path, column, header } => RangeError {
                    key: if column == self.time_column { "manoeuvre.time_column" } else { "manoeuvre.speed_column" }.into(),
                    value: column,
                    allowed: format!("a column of {}: {header}", path.display()),
                }
                .into(),
                e => e,
            })?
        } else {
            let rows = self.duration_s / self.dt_s;
            if rows >= scenario::MAX_ROWS as f64 {
                return Err(RangeError {
                    key: "manoeuvre.duration_s".into(),
                    value: self.duration_s.to_string(),
                    allowed: format!("below {} steps of manoeuvre.dt_s = {} s", scenario::MAX_ROWS, self.dt_s),
                }
                .into());
            }
            (0..rows.round() as usize + 1).map(|k| self.leader_speed_mps(k as f64 * self.dt_s, braking_limit_mps2)).collect()
        };
        Ok(self.behind(leader))
    }

    /// Every vehicle's speed profile behind the `leader`'s, from the spacing policy, and
    /// the initial positions.
    ///
    /// Under `time_headway` each follower's reference speed is the one that keeps
    /// `d0 + h v` to the reference ahead at every step with positions advanced by the
    /// trapezoid rule (as `from_speeds` advances them): from
    /// `x_ahead(k+1) - x(k) - dt (v(k) + v(k+1)) / 2 = d0 + h v(k+1)`.
    fn behind(&self, leader: Vec<f64>) -> (Vec<Vec<f64>>, Vec<f64>) {
        let (rows, dt) = (leader.len(), self.dt_s);
        let s = &self.spacing;
        let gap0 = match s.policy {
            Policy::ConstantDistance => s.distance_m,
            Policy::TimeHeadway => s.standstill_m + s.time_headway_s * leader[0],
        };
        let mut speeds = vec![leader];
        let starts: Vec<f64> = (0..=self.followers).map(|i| gap0 * (self.followers - i) as f64).collect();
        for w in starts.windows(2) {
            let (ahead_start, start) = (w[0], w[1]);
            let ahead = speeds.last().expect("the leader is there");
            let own = match s.policy {
                Policy::ConstantDistance => ahead.clone(),
                Policy::TimeHeadway => {
                    // Positions by the trapezoid rule, from each one's start.
                    let (mut x_ahead, mut x) = (ahead_start, start);
                    let mut v = vec![ahead[0]];
                    for k in 0..rows - 1 {
                        x_ahead += dt * (ahead[k] + ahead[k + 1]) / 2.0;
                        let next = ((x_ahead - x - dt * v[k] / 2.0 - s.standstill_m) / (s.time_headway_s + dt / 2.0)).max(0.0);
                        x += dt * (v[k] + next) / 2.0;
                        v.push(next);
                    }
                    v
                }
            };
            speeds.push(own);
        }
        (speeds, starts)
    }

    /// Where the reference comes from, for messages.
    pub fn describe(&self) -> String {
        let policy = match self.spacing.policy {
            Policy::ConstantDistance => format!("{} m apart", self.spacing.distance_m),
            Policy::TimeHeadway => format!("{} m + {} s x speed apart", self.spacing.standstill_m, self.spacing.time_headway_s),
        };
        match self.profile {
            Profile::LeaderCsv => format!("the leader of {} ({} followers {policy})", self.leader_csv, self.followers),
            profile => format!("built-in manoeuvre {} ({} followers {policy})", param_schema::spelled(&profile), self.followers),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(profile: Profile) -> ManoeuvreParams {
        ManoeuvreParams { profile, ..Default::default() }
    }

    #[test]
    fn the_leader_drives_each_profile_as_its_formula_says() {
        let m = with(Profile::Sinusoid);
        assert_eq!(m.leader_speed_mps(4.9, 9.0), m.speed_mps);
        // A quarter period (1.25 s at 0.2 Hz) after the start: the top.
        assert!((m.leader_speed_mps(6.25, 9.0) - 110.0 / 3.6).abs() < 1e-12);
        let b = with(Profile::Braking);
        // 100 to 18 km/h at 8 m/s^2: 2.847 s.
        assert!((b.leader_speed_mps(6.0, 9.0) - (100.0 / 3.6 - 8.0)).abs() < 1e-12);
        assert_eq!(b.leader_speed_mps(5.0 + 2.85, 9.0), 5.0);
        let g = with(Profile::StopAndGo);
        let stopped = 5.0 + g.speed_mps / 8.0;
        assert_eq!(g.leader_speed_mps(stopped + 1.0, 9.0), 0.0);
        assert!((g.leader_speed_mps(stopped + 5.0 + 2.0, 9.0) - 3.0).abs() < 1e-12);
        assert_eq!(g.leader_speed_mps(1000.0, 9.0), g.speed_mps);
        assert!((with(Profile::SpeedStep).leader_speed_mps(5.0, 9.0) - 110.0 / 3.6).abs() < 1e-12);
        // 100 km/h to a stop at 9 m/s^2: 3.086 s.
        let e = with(Profile::Emergency);
        assert!((e.leader_speed_mps(6.0, 9.0) - (100.0 / 3.6 - 9.0)).abs() < 1e-12);
        assert_eq!(e.leader_speed_mps(5.0 + 3.09, 9.0), 0.0);
    }

    #[test]
    fn time_headway_references_keep_their_gap_at_every_step() {
        let m = ManoeuvreParams { spacing: SpacingParams { policy: Policy::TimeHeadway, ..Default::default() }, ..with(Profile::StopAndGo) };
        let (speeds, starts) = m.speeds(9.0).unwrap();
        let scenario = crate::scenario::Scenario::from_speeds("test".into(), m.dt_s, speeds, &starts).unwrap();
        assert_eq!(scenario.followers.len(), 4);
        assert_eq!(*starts.last().unwrap(), 0.0);
        let mut ahead = &scenario.leader;
        for f in &scenario.followers {
            for k in 0..scenario.len() {
                let gap = ahead.position_m[k] - f.position_m[k];
                assert!((gap - (5.0 + 1.0 * f.speed_mps[k])).abs() < 1e-9, "step {k}: gap {gap} at {} m/s", f.speed_mps[k]);
                assert!(f.speed_mps[k] >= 0.0);
            }
            ahead = f;
        }
        // Each reference is the one ahead through a first-order lag of h: the first
        // follower, 8 m/s behind a leader braking at 8 m/s^2 when it stops (a ramp's lag),
        // is within 8 e^-4.9 m/s of a stop 4.9 s later, and so 5 m behind it.
        let k = ((5.0 + m.speed_mps / 8.0 + 4.9) / 0.1) as usize;
        assert!(scenario.followers[0].speed_mps[k] < 0.1, "{}", scenario.followers[0].speed_mps[k]);
        assert!(scenario.followers[3].speed_mps[k] > scenario.followers[0].speed_mps[k]);
    }

    #[test]
    fn constant_distance_references_drive_the_leaders_speed_a_distance_apart() {
        let (speeds, starts) = with(Profile::Braking).speeds(9.0).unwrap();
        assert_eq!(starts, vec![80.0, 60.0, 40.0, 20.0, 0.0]);
        assert!(speeds.iter().all(|v| v == &speeds[0]) && speeds[0].len() == 601);
    }

    #[test]
    fn a_leader_that_would_reverse_is_refused_by_key() {
        let refused = |m: ManoeuvreParams| match m.speeds(9.0) {
            Err(ScenarioError::Parameter(e)) => e.key,
            other => panic!("{other:?}"),
        };
        assert_eq!(refused(ManoeuvreParams { amplitude_mps: 30.0, ..with(Profile::Sinusoid) }), "manoeuvre.amplitude_mps");
        assert_eq!(refused(ManoeuvreParams { target_speed_mps: 30.0, ..with(Profile::Braking) }), "manoeuvre.target_speed_mps");
        assert_eq!(refused(ManoeuvreParams { followers: 0, ..with(Profile::Braking) }), "manoeuvre.followers");
        assert_eq!(refused(with(Profile::LeaderCsv)), "manoeuvre.leader_csv");
        // 1e8 steps: refused before any is computed.
        assert_eq!(refused(ManoeuvreParams { duration_s: 1e5, dt_s: 0.001, ..with(Profile::Braking) }), "manoeuvre.duration_s");
    }

    #[test]
    fn a_leaders_csv_is_sampled_at_the_step_and_the_platoon_follows_from_the_policy() {
        let dir = std::env::temp_dir().join(format!("platoon_leader_csv_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("leader.csv");
        // Uneven rows (a dropped sample between 0.2 and 0.5 s), times from 10 s on, other
        // columns around.
        std::fs::write(&file, "Id,Time,Speed1,Other\n7,10.0,20,x\n7,10.2,22,x\n7,10.5,19,x\n7,10.6,19.5,x\n").unwrap();
        let m = ManoeuvreParams {
            leader_csv: file.to_str().unwrap().into(),
            speed_column: "Speed1".into(),
            spacing: SpacingParams { policy: Policy::TimeHeadway, ..Default::default() },
            ..with(Profile::LeaderCsv)
        };
        let (speeds, starts) = m.speeds(9.0).unwrap();
        let expected = [20.0, 21.0, 22.0, 21.0, 20.0, 19.0, 19.5];
        assert_eq!(speeds[0].len(), expected.len());
        for (v, e) in speeds[0].iter().zip(expected) {
            assert!((v - e).abs() < 1e-9, "{:?}", speeds[0]);
        }
        // Time headway from the file's first speed: 5 m + 1 s x 20 m/s apart.
        assert_eq!(starts, vec![100.0, 75.0, 50.0, 25.0, 0.0]);
        let refused = |time: &str, speed: &str| {
            ManoeuvreParams { time_column: time.into(), speed_column: speed.into(), ..m.clone() }.speeds(9.0).unwrap_err().to_string()
        };
        for (time, speed, key) in [("Time", "Speed_1", "speed_column = Speed_1"), ("time", "Speed1", "time_column = time")] {
            let e = refused(time, speed);
            assert!(e.contains(&format!("parameter manoeuvre.{key} is out of range: a column of")) && e.ends_with(": Id,Time,Speed1,Other"), "{e}");
        }
        assert!(refused("Other", "Speed1").contains("line 2, column `Other`: value `x` is not a finite number"));
        std::fs::write(&file, "Time,Speed1\n0,20\n0.1,-0.5\n").unwrap();
        assert!(refused("Time", "Speed1").contains("line 3, column `Speed1`: speed -0.5 m/s is below 0"));
        std::fs::write(&file, "Time,Speed1\n0,20\n0.1,20\n0.1,20\n").unwrap();
        assert!(refused("Time", "Speed1").contains("line 4: time 0.1 s does not follow 0.1 s"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
