//! The platoon MPC as a quadratic program, apart from any solver:
//! `minimize 1/2 x' P x + q' x  subject to  A x + s = b, s in {0}^n_eq x R+^n_ineq`.
//!
//! Decision variables, per follower i (blocks in platoon order):
//! `e[n] = x[n] - x_ref[k+n]` for the predicted states n = 1..=M (position, speed,
//! acceleration) and `w[n] = u[n] - u_prev` for the inputs n = 0..N-1.
//! The dynamics of equation (2) are equality constraints, (20)-(22) are inequalities.
//! In these error coordinates the linear cost is zero in the sparse form and only the
//! right-hand side `b` changes from step to step, so a backend is set up once per problem
//! shape and reused with new data. The condensed form of equation (23) (inputs only) is
//! kept as an option; it changes q and b per step.
//!
//! A relaxed problem (solved when the hard one has no usable solution) gives each speed
//! bound (21) and gap bound (20) of every vehicle and predicted step a nonnegative slack
//! with a linear price (an exact penalty: the violations are summed over the horizon, so
//! every step's counts). Its emergency form, solved where some follower may have to brake
//! beyond a_min or to a stop, gives a_min (22) a slack too, and keeps two rows hard: each
//! acceleration above the vehicle's braking floor (the emergency deceleration, or a_min
//! where none is needed), and each speed at least 0 (a vehicle stops, it does not back
//! up to reach its reference).
//!
//! Cost, as in equations (19) and (23): `sum_{n=1}^{N-1} sum_i q1 e_p^2 + q2 e_v^2 + q3 e_a^2`
//! (n = 0 is the measured state, a constant; Omega's last block is zero) plus the
//! control-change term chosen by [`ControlChangeCost`].

use super::{ControlChangeCost, Formulation, MpcInput, MpcParams};

/// Problem shape: I vehicles, M predicted states, N inputs.
#[derive(Debug, Clone, Copy)]
struct Shape {
    formulation: Formulation,
    vehicles: usize,
    horizon: usize,
    states: usize,
    /// Which problem; a relaxed one has [`Shape::slacks`] slack variables per vehicle and
    /// predicted step, after all vehicle blocks.
    problem: Problem,
}

/// The problems of one shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Problem {
    /// (20)-(22) hard.
    Hard,
    /// The speed and gap bounds with slacks.
    Relaxed,
    /// As `Relaxed`, a_min with a slack too, above the braking floor and a standstill.
    Emergency,
}

/// The slacks of a relaxed problem, per vehicle and predicted step: speed below v_max,
/// above v_min, gap above d_min, below d_max, and in the emergency form acceleration above
/// a_min ([`super::RelaxationParams`]).
const SLACKS: usize = 5;
const SPEED_MAX: usize = 0;
const SPEED_MIN: usize = 1;
const GAP_MIN: usize = 2;
const GAP_MAX: usize = 3;
const ACCEL_MIN: usize = 4;

impl Shape {
    /// State variables per vehicle: the sparse form's position and speed errors of
    /// x[2..=M] (x[1]'s are constants).
    fn state_vars(&self) -> usize {
        match self.formulation {
            Formulation::Sparse => 2 * self.states.saturating_sub(1),
            Formulation::Condensed => 0,
        }
    }
    /// Variables of one vehicle, kept together: its inputs, then its states.
    fn block(&self) -> usize {
        self.horizon + self.state_vars()
    }
    /// Slack variables per vehicle and predicted step.
    fn slacks(&self) -> usize {
        match self.problem {
            Problem::Hard => 0,
            Problem::Relaxed => ACCEL_MIN,
            Problem::Emergency => SLACKS,
        }
    }
    fn n_vars(&self) -> usize {
        self.vehicles * self.block() + self.slacks() * self.vehicles * self.states
    }
    /// Slack `kind` of vehicle i at predicted step `step` (1..=M), if the problem has it.
    fn slack(&self, i: usize, step: usize, kind: usize) -> Option<usize> {
        (kind < self.slacks()).then(|| self.vehicles * self.block() + self.slacks() * ((step - 1) * self.vehicles + i) + kind)
    }
    /// Input deviation w[n] of vehicle i.
    fn w(&self, i: usize, n: usize) -> usize {
        i * self.block() + n
    }
}

/// A state-error component: vehicle, predicted step n (0 = measured), component (p, v, a).
#[derive(Debug, Clone, Copy)]
struct StateRef {
    vehicle: usize,
    step: usize,
    component: usize,
}

/// The linear part `sum coef * x[var]` of an affine state-error expression. It depends only
/// on the problem shape; the constant, which carries the step's data, is kept apart
/// ([`Constants`]).
#[derive(Debug, Clone, Default)]
struct Expr {
    terms: Vec<(usize, f64)>,
}

impl Expr {
    fn var(index: usize) -> Self {
        Self { terms: vec![(index, 1.0)] }
    }
    /// `sum scale_k * parts_k`, with equal variables merged so condensed expressions stay
    /// at one term per input.
    fn combine(parts: &[(f64, &Expr)]) -> Self {
        let mut terms: Vec<(usize, f64)> = Vec::new();
        for &(s, e) in parts {
            if s != 0.0 {
                terms.extend(e.terms.iter().map(|&(v, k)| (v, s * k)));
            }
        }
        merge_terms(&mut terms);
        Self { terms }
    }
}

/// Sorts sparse `(index, coefficient)` terms by index, adds those of equal index and drops
/// zeros.
pub(crate) fn merge_terms(terms: &mut Vec<(usize, f64)>) {
    terms.sort_by_key(|t| t.0);
    terms.dedup_by(|b, a| {
        if a.0 == b.0 {
            a.1 += b.1;
            true
        } else {
            false
        }
    });
    terms.retain(|t| t.1 != 0.0);
}

/// State errors of all vehicles and steps as expressions, plus the state variables the
/// sparse form introduces with their defining dynamics (`x[var] = definition`).
#[derive(Debug, Clone)]
struct Expressions {
    /// `e[i][n][c]` for n = 0..=M.
    e: Vec<Vec<[Expr; 3]>>,
    definitions: Vec<(usize, Expr)>,
}

impl Expressions {
    fn at(&self, s: StateRef) -> &Expr {
        &self.e[s.vehicle][s.step][s.component]
    }
}

/// Rolls equation (2) forward in error coordinates,
/// `e[n+1] = A e[n] + B w[n] + (A r[n] + B u_prev - r[n+1])`, with `e[0]` measured.
/// Sparse form: position and speed errors that depend on inputs become variables defined by
/// that equation; the acceleration, `a[n+1] = (dt/tau)(u[n] - v[n])`, is no state of its
/// own and stays an expression, and x[1]'s position and speed are constants. Condensed
/// form: everything stays an expression in the inputs. [`Constants::fill`] rolls the
/// constants the same way.
fn expressions(shape: &Shape, models: &[Model]) -> Expressions {
    let mut definitions = Vec::new();
    let e = (0..shape.vehicles)
        .map(|i| {
            let mut next_var = shape.w(i, 0) + shape.horizon;
            let m = &models[i];
            let mut e: Vec<[Expr; 3]> = vec![Default::default()];
            for n in 0..shape.states {
                let w = Expr::var(shape.w(i, n));
                let prev = &e[n];
                let next: [Expr; 3] = [0, 1, 2].map(|c| Expr::combine(&[(m.a[c][0], &prev[0]), (m.a[c][1], &prev[1]), (m.a[c][2], &prev[2]), (m.b[c], &w)]));
                let next = match shape.formulation {
                    Formulation::Condensed => next,
                    Formulation::Sparse => {
                        let [p, v, a] = next;
                        let mut keep = |x: Expr| {
                            if x.terms.is_empty() {
                                x
                            } else {
                                let z = next_var;
                                next_var += 1;
                                definitions.push((z, x));
                                Expr::var(z)
                            }
                        };
                        let p = keep(p);
                        let v = keep(v);
                        [p, v, a]
                    }
                };
                e.push(next);
            }
            e
        })
        .collect();
    Expressions { e, definitions }
}

/// The constants of [`Expressions`] for one step's data: `e[i][n][c]` flattened, and those
/// of the sparse form's definitions in their order.
#[derive(Debug, Clone, Default)]
struct Constants {
    e: Vec<[f64; 3]>,
    definitions: Vec<f64>,
}

impl Constants {
    fn at(&self, shape: &Shape, s: StateRef) -> f64 {
        self.e[s.vehicle * (shape.states + 1) + s.step][s.component]
    }

    /// The recursion of [`expressions`] on the constants alone: a variable the sparse form
    /// introduced has constant 0, its definition the constant the recursion gives.
    fn fill(&mut self, shape: &Shape, models: &[Model], ex: &Expressions, input: &MpcInput) {
        self.e.clear();
        self.definitions.clear();
        for (i, m) in models.iter().enumerate() {
            let reference = &input.reference[i];
            let r = |n: usize| [reference.position_m[n], reference.speed_mps[n], reference.acceleration_mps2[n]];
            let (x0, u_prev, r0) = (input.state[i], input.previous_input_mps[i], r(0));
            self.e.push([0, 1, 2].map(|c| x0[c] - r0[c]));
            for n in 0..shape.states {
                let (rn, r_next) = (r(n), r(n + 1));
                let ar = mat_vec(&m.a, &rn);
                let prev = *self.e.last().expect("e[0] pushed");
                let mut next = [0.0; 3];
                for (c, out) in next.iter_mut().enumerate() {
                    let mut v = ar[c] + m.b[c] * u_prev - r_next[c];
                    for (k, &pk) in prev.iter().enumerate() {
                        if m.a[c][k] != 0.0 {
                            v += m.a[c][k] * pk;
                        }
                    }
                    *out = v;
                }
                if shape.formulation == Formulation::Sparse {
                    for (c, value) in next.iter_mut().enumerate().take(2) {
                        if !ex.e[i][n + 1][c].terms.is_empty() {
                            self.definitions.push(*value);
                            *value = 0.0;
                        }
                    }
                }
                self.e.push(next);
            }
        }
    }
}

/// Discrete model of equation (3) with alpha = 1, beta = 0 (the command is a speed).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Model {
    a: [[f64; 3]; 3],
    b: [f64; 3],
}

impl Model {
    pub(crate) fn new(dt: f64, tau: f64) -> Self {
        Self { a: [[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, -dt / tau, 0.0]], b: [0.0, 0.0, dt / tau] }
    }

    /// The state [position, speed, acceleration] a step after `x`, on input `u` [m/s].
    pub(crate) fn step(&self, x: [f64; 3], u: f64) -> [f64; 3] {
        let ax = mat_vec(&self.a, &x);
        [0, 1, 2].map(|c| ax[c] + self.b[c] * u)
    }
}

fn mat_vec(m: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// An inequality row `sum coef * e - slack <= bound` in state-error terms.
#[derive(Debug, Clone)]
struct Row {
    terms: Vec<(StateRef, f64)>,
    slack: Option<usize>,
}

/// Inequality rows per vehicle and predicted step: those of (20)-(22), and in the
/// emergency form the braking floor and the standstill.
fn rows_per_state(shape: &Shape) -> usize {
    if shape.problem == Problem::Emergency {
        8
    } else {
        6
    }
}

/// The inequality rows in the order [`fill_bounds`] writes their bounds; a relaxed problem
/// adds `-slack <= 0` for each slack at the end.
fn ineq_rows(shape: &Shape) -> Vec<Row> {
    let mut rows = Vec::with_capacity((shape.states * rows_per_state(shape) + shape.slacks()) * shape.vehicles);
    for step in 1..=shape.states {
        for i in 0..shape.vehicles {
            let at = |vehicle, component| StateRef { vehicle, step, component };
            rows.push(Row { terms: vec![(at(i, 1), 1.0)], slack: shape.slack(i, step, SPEED_MAX) });
            rows.push(Row { terms: vec![(at(i, 1), -1.0)], slack: shape.slack(i, step, SPEED_MIN) });
            rows.push(Row { terms: vec![(at(i, 2), 1.0)], slack: None });
            rows.push(Row { terms: vec![(at(i, 2), -1.0)], slack: shape.slack(i, step, ACCEL_MIN) });
            if shape.problem == Problem::Emergency {
                rows.push(Row { terms: vec![(at(i, 2), -1.0)], slack: None });
                rows.push(Row { terms: vec![(at(i, 1), -1.0)], slack: None });
            }
            // Gap g = c + e_ahead - e_i to the vehicle ahead (e_ahead = 0 for the leader).
            let (mut lower, mut upper) = (vec![(at(i, 0), 1.0)], vec![(at(i, 0), -1.0)]);
            if i > 0 {
                lower.push((at(i - 1, 0), -1.0));
                upper.push((at(i - 1, 0), 1.0));
            }
            // g >= d_min, g <= d_max.
            rows.push(Row { terms: lower, slack: shape.slack(i, step, GAP_MIN) });
            rows.push(Row { terms: upper, slack: shape.slack(i, step, GAP_MAX) });
        }
    }
    if shape.problem != Problem::Hard {
        let slacks = shape.vehicles * shape.block()..shape.n_vars();
        rows.extend(slacks.map(|v| Row { terms: Vec::new(), slack: Some(v) }));
    }
    rows
}

/// A sparse matrix as triplets (duplicates add up); `upper` keeps only the upper triangle
/// (for P).
#[derive(Debug, Clone, Default)]
pub struct Triplets {
    pub rows: Vec<usize>,
    pub cols: Vec<usize>,
    pub vals: Vec<f64>,
    upper: bool,
    /// Rows and columns.
    pub shape: (usize, usize),
}

impl Triplets {
    /// An empty matrix of `shape` (rows, columns); `upper` keeps only the upper triangle.
    pub fn new(shape: (usize, usize), upper: bool) -> Self {
        Self { shape, upper, ..Default::default() }
    }

    /// Adds `v` at (r, c); zeros are not stored.
    pub fn push(&mut self, r: usize, c: usize, v: f64) {
        if v != 0.0 {
            let (r, c) = if self.upper && r > c { (c, r) } else { (r, c) };
            self.rows.push(r);
            self.cols.push(c);
            self.vals.push(v);
        }
    }
}

/// A convex QP as the backends take it:
/// `minimize 1/2 x' P x + q' x  subject to  A x + s = b, s in {0}^n_eq x R+^n_ineq`.
#[derive(Debug, Clone)]
pub struct Qp {
    /// Rows of `a` that are equalities (the first ones); the rest are `A x <= b`.
    pub n_eq: usize,
    pub n_ineq: usize,
    /// Upper triangle of the Hessian.
    pub p: Triplets,
    pub a: Triplets,
    pub q: Vec<f64>,
    pub b: Vec<f64>,
}

/// The QP of one problem shape (vehicles, dt): its structure, fixed while the shape holds,
/// and the data of the current step (`q`, `b`), written by [`PlatoonQp::fill`].
#[derive(Debug, Clone)]
pub struct PlatoonQp {
    shape: Shape,
    pub dt_s: f64,
    models: Vec<Model>,
    /// The state errors' linear parts, and their constants at the current step.
    ex: Expressions,
    constants: Constants,
    /// Inequality rows; those in `constant_rows` involve no variable and are checked
    /// directly instead of being passed to the solver.
    rows: Vec<Row>,
    constant_rows: Vec<bool>,
    bounds: Vec<f64>,
    /// Linear cost of each slack kind (relaxed problems).
    penalties: [f64; SLACKS],
    /// The QP; P has every diagonal entry present.
    pub qp: Qp,
}

impl PlatoonQp {
    /// The QP of `params` in `formulation` for vehicles with the lag time constants `tau_s`,
    /// stepped every `dt_s`, as `problem` bounds it ([`super::RelaxationParams`]).
    pub fn new(params: &MpcParams, formulation: Formulation, tau_s: &[f64], dt_s: f64, problem: Problem) -> Self {
        let p = params;
        let vehicles = tau_s.len();
        let shape = Shape { formulation, vehicles, horizon: p.horizon, states: p.predicted_states(), problem };
        let models: Vec<Model> = tau_s.iter().map(|&tau| Model::new(dt_s, tau)).collect();
        let ex = expressions(&shape, &models);
        let n = shape.n_vars();
        debug_assert_eq!(ex.definitions.len(), vehicles * shape.state_vars());

        let mut pm = Triplets::new((n, n), true);
        let w = &p.weights;
        let weight = [w.position, w.speed, w.acceleration];
        for i in 0..vehicles {
            for step in cost_steps(p, &shape) {
                for (component, &qc) in weight.iter().enumerate() {
                    let e = ex.at(StateRef { vehicle: i, step, component });
                    for &(a, ka) in &e.terms {
                        for &(b, kb) in &e.terms {
                            // Hessian of qc (sum k x)^2 is 2 qc k k'; P keeps its upper triangle.
                            if a <= b {
                                pm.push(a, b, 2.0 * qc * ka * kb);
                            }
                        }
                    }
                }
            }
        }
        let q4 = w.control_change;
        match p.control_change_cost {
            ControlChangeCost::SumOfSquares => {
                for i in 0..vehicles {
                    for step in 0..p.horizon {
                        let k = shape.w(i, step);
                        let last = step + 1 == p.horizon;
                        pm.push(k, k, if last { 2.0 * q4 } else { 4.0 * q4 });
                        if !last {
                            pm.push(k, shape.w(i, step + 1), -2.0 * q4);
                        }
                    }
                }
            }
            ControlChangeCost::SquareOfSum => {
                for i in 0..vehicles {
                    for j in i..vehicles {
                        pm.push(shape.w(i, p.horizon - 1), shape.w(j, p.horizon - 1), 2.0 * q4);
                    }
                }
            }
        }
        // Keep every diagonal entry present so the KKT pattern does not depend on weights.
        for k in 0..n {
            pm.rows.push(k);
            pm.cols.push(k);
            pm.vals.push(0.0);
        }

        let rows = ineq_rows(&shape);
        let constant_rows: Vec<bool> = rows.iter().map(|r| r.slack.is_none() && r.terms.iter().all(|&(s, _)| ex.at(s).terms.is_empty())).collect();
        let n_eq = ex.definitions.len();
        let n_ineq = constant_rows.iter().filter(|c| !**c).count();
        let m = n_eq + n_ineq;
        let mut am = Triplets::new((m, n), false);
        for (row, (z, def)) in ex.definitions.iter().enumerate() {
            am.push(row, *z, 1.0);
            for &(v, k) in &def.terms {
                am.push(row, v, -k);
            }
        }
        let solver_rows = rows.iter().zip(&constant_rows).filter(|(_, c)| !**c).map(|(t, _)| t);
        for (row, r) in (n_eq..).zip(solver_rows) {
            for &(s, coef) in &r.terms {
                for &(v, k) in &ex.at(s).terms {
                    am.push(row, v, coef * k);
                }
            }
            if let Some(slack) = r.slack {
                am.push(row, slack, -1.0);
            }
        }
        let bounds = vec![0.0; rows.len()];
        let r = &p.relaxation;
        let penalties = [r.speed_max_penalty, r.speed_min_penalty, r.gap_min_penalty, r.gap_max_penalty, r.accel_min_penalty];
        // Placeholders: the real q and b are written before every solve.
        let qp = Qp { n_eq, n_ineq, p: pm, a: am, q: vec![0.0; n], b: vec![1.0; m] };
        Self { shape, dt_s, models, ex, constants: Constants::default(), rows, constant_rows, bounds, penalties, qp }
    }

    /// The number of vehicles.
    pub fn vehicles(&self) -> usize {
        self.shape.vehicles
    }

    /// The form the QP is posed in.
    pub fn formulation(&self) -> Formulation {
        self.shape.formulation
    }

    /// Writes q and b for one input. Returns false when a row without variables (a bound on
    /// x[1]'s position or speed, which no input can move) is violated: then no command
    /// can satisfy the constraints.
    pub fn fill(&mut self, params: &MpcParams, input: &MpcInput) -> bool {
        let shape = self.shape;
        let c = &mut self.constants;
        c.fill(&shape, &self.models, &self.ex, input);
        let qp = &mut self.qp;
        qp.b[..qp.n_eq].copy_from_slice(&c.definitions);
        fill_bounds(params, &shape, input, &mut self.bounds);
        let mut feasible = true;
        let mut row = qp.n_eq;
        for ((r, &bound), &constant) in self.rows.iter().zip(&self.bounds).zip(&self.constant_rows) {
            let slack = bound - r.terms.iter().map(|&(s, coef)| coef * c.at(&shape, s)).sum::<f64>();
            if constant {
                feasible &= slack >= -1e-9;
            } else {
                qp.b[row] = slack;
                row += 1;
            }
        }
        // q = 2 q_c * c * d(e)/dx for every cost term, and the slacks' prices.
        qp.q.iter_mut().for_each(|x| *x = 0.0);
        for step in 1..=shape.states {
            for i in 0..shape.vehicles {
                for (kind, &price) in self.penalties.iter().enumerate() {
                    if let Some(v) = shape.slack(i, step, kind) {
                        qp.q[v] = price;
                    }
                }
            }
        }
        let w = &params.weights;
        let weight = [w.position, w.speed, w.acceleration];
        for i in 0..shape.vehicles {
            for step in cost_steps(params, &shape) {
                for (component, &qc) in weight.iter().enumerate() {
                    let at = StateRef { vehicle: i, step, component };
                    let ec = c.at(&shape, at);
                    for &(v, k) in &self.ex.at(at).terms {
                        qp.q[v] += 2.0 * qc * ec * k;
                    }
                }
            }
        }
        feasible
    }

    /// The input deviations `w` of a solution `x`, vehicle by vehicle (the condensed
    /// form's variables).
    pub fn input_values(&self, x: &[f64]) -> Vec<f64> {
        (0..self.shape.vehicles).flat_map(|i| (0..self.shape.horizon).map(move |n| x[self.shape.w(i, n)])).collect()
    }

    /// The first speed command of each vehicle in a solution `x`: `w[0] + u_prev`.
    pub fn first_commands(&self, x: &[f64], previous_input_mps: &[f64]) -> Vec<f64> {
        (0..self.shape.vehicles).map(|i| x[self.shape.w(i, 0)] + previous_input_mps[i]).collect()
    }

    /// Every planned speed command `w[n] + u_prev` of a solution `x`, vehicle by vehicle (N
    /// each).
    pub fn planned_commands(&self, x: &[f64], previous_input_mps: &[f64]) -> Vec<f64> {
        let n = self.shape.horizon;
        (0..self.shape.vehicles).flat_map(|i| (0..n).map(move |k| x[self.shape.w(i, k)] + previous_input_mps[i])).collect()
    }
}

/// Steps whose state errors carry cost: 1..N-1 (x[N], if present, has Omega's zero block).
fn cost_steps(params: &MpcParams, shape: &Shape) -> std::ops::RangeInclusive<usize> {
    1..=shape.states.min(params.horizon - 1)
}

/// Bounds of the inequality rows in state-error terms, in [`ineq_rows`] order.
fn fill_bounds(params: &MpcParams, shape: &Shape, input: &MpcInput, out: &mut [f64]) {
    let p = params;
    // v_min gives way, down to a stop, where a follower could not stop behind the vehicle
    // ahead from it.
    let speed_min: Vec<f64> =
        (0..shape.vehicles).map(|i| if input.stoppable_speed_mps(p, i) < p.speed_min_mps { p.speed_min_mps.min(0.0) } else { p.speed_min_mps }).collect();
    let emergency = shape.problem == Problem::Emergency;
    let floor: Vec<f64> = if emergency { (0..shape.vehicles).map(|i| input.braking_floor_mps2(p, i)).collect() } else { Vec::new() };
    let mut row = 0;
    for step in 1..=shape.states {
        for (i, (r, speed_min)) in input.reference.iter().zip(&speed_min).enumerate() {
            let ahead = if i == 0 { input.leader_position_m[step] } else { input.reference[i - 1].position_m[step] };
            let gap = ahead - r.position_m[step];
            let accel = r.acceleration_mps2[step];
            out[row..row + 4].copy_from_slice(&[
                p.speed_max_mps - r.speed_mps[step],
                r.speed_mps[step] - speed_min,
                p.accel_max_mps2 - accel,
                accel - p.accel_min_mps2,
            ]);
            row += 4;
            if let Some(floor) = floor.get(i) {
                // The speed of step 1 is the measured state's (its acceleration acts
                // already): from below 0 there, the standstill is the speed it has.
                let standstill = speed_min.min(0.0).min(input.state[i][1] + input.state[i][2] * input.dt_s);
                out[row..row + 2].copy_from_slice(&[accel - floor, r.speed_mps[step] - standstill]);
                row += 2;
            }
            out[row..row + 2].copy_from_slice(&[gap - p.gap_min_m, p.gap_max_m - gap]);
            row += 2;
        }
    }
}
