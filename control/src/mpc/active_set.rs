//! A dual active-set QP solver for the condensed platoon QP: Goldfarb and Idnani's method
//! (Math. Programming 27, 1983) in range-space form, for Hessians that are block diagonal.
//!
//! Problem: `minimize 1/2 x' H x + q' x  subject to  A x <= b`, H positive definite on
//! every variable a constraint involves. In the condensed platoon QP each follower's inputs
//! form one block of H (the state costs and `sum_of_squares` control change are per
//! vehicle); `square_of_sum` adds a block of the last inputs, which no constraint touches
//! when the terminal state is not predicted. The blocks are found from H's sparsity
//! pattern, so nothing here knows about platoons.
//!
//! Method. The iterate `x` always minimizes the cost subject to the active rows `W` held as
//! equalities, with multipliers `lambda >= 0` (dual feasible). Each iteration takes the most
//! violated row `p` (by distance `(a'x - b)/|a|`) and moves x along `-z`,
//! `z = H^-1 a_p - Y_W S^-1 A_W H^-1 a_p` (`Y_W = H^-1 A_W'`, `S = A_W H^-1 A_W'`) until `p`
//! holds (full step: `p` joins W) or a multiplier of W reaches zero (partial step: that
//! row leaves W). When no step of any length helps (`a_p` depends on the active rows and no
//! multiplier can make room), no `x` satisfies the rows: the QP is primal infeasible, found
//! from the rows' geometry rather than from an approximate certificate. Without a violated
//! row the iterate is optimal.
//!
//! Cost. `H^-1` is applied per block with its Cholesky factor, computed once per problem
//! structure (H does not change from step to step). A row touches one or two blocks (a
//! gap row touches the vehicle ahead), so `H^-1 a` is two small triangular solves; `S` is
//! kept as a Cholesky factor updated in `O(k^2)` per change of W (appended row; deletion by
//! a rank-one update). A solve from the previous step's active set (`warm_start`) first
//! re-forms W's equality problem and drops rows whose multipliers turn negative, so a
//! closed loop usually needs no iteration or one or two.
//!
//! At the end `x` and `lambda` are recomputed from `W`'s factorization (not the sum of
//! the steps) and the rows checked again, so the solution is the exact KKT point of its
//! active set up to rounding.

use super::qp::{merge_terms, Qp, Triplets};
use super::{BackendSolution, MpcError, QpBackend, SolveStatus};

/// Settings of the active-set solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveSetSettings {
    /// Changes of the active set (rows added or dropped) before giving up.
    pub max_iter: u32,
    /// A row is violated when `a'x - b > tol_feas (1 + |b|)`.
    pub tol_feas: f64,
    /// Start from the previous solve's active set.
    pub warm_start: bool,
}

/// Why the active-set solver does not apply to a QP (then Clarabel solves it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotApplicable {
    #[error("the QP has {0} equality rows; the active-set backend solves the condensed form, which has none")]
    Equalities(usize),
    /// Singular in a variable a row involves, or not semidefinite at all.
    #[error("the Hessian is singular in variable {0}, which a constraint involves, or indefinite there")]
    Singular(usize),
}

/// Relative pivot below which a Hessian block counts as singular.
const SINGULAR_PIVOT: f64 = 1e-10;
/// A row whose step direction keeps less than this fraction of `a' H^-1 a` is linearly
/// dependent on the active rows.
const DEPENDENT: f64 = 1e-11;

/// One diagonal block of H: its variables are `start..start + size` (internal order) and
/// `chol` is its lower Cholesky factor, row-major.
#[derive(Debug, Clone)]
struct Block {
    start: usize,
    size: usize,
    chol: Vec<f64>,
    /// For a block no constraint touches whose H is only semidefinite: that H (row-major);
    /// `chol` then factors it regularized, which gives the minimum-norm minimizer.
    semidefinite: Option<Vec<f64>>,
}

impl Block {
    /// Solves `H_b v = v` in place.
    fn solve(&self, v: &mut [f64]) {
        let (n, l) = (self.size, &self.chol);
        for i in 0..n {
            let row = &l[i * n..i * n + i];
            let s: f64 = row.iter().zip(&v[..i]).map(|(a, b)| a * b).sum();
            v[i] = (v[i] - s) / l[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = v[i];
            for j in i + 1..n {
                s -= l[j * n + i] * v[j];
            }
            v[i] = s / l[i * n + i];
        }
    }
}

/// Lower Cholesky factor of the dense symmetric `h` (n x n, row-major), or the index of the
/// first pivot below `SINGULAR_PIVOT` times the largest diagonal entry.
fn cholesky(h: &[f64], n: usize) -> Result<Vec<f64>, usize> {
    let scale = (0..n).map(|i| h[i * n + i].abs()).fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let mut l = vec![0.0; n * n];
    for j in 0..n {
        let d = h[j * n + j] - (0..j).map(|k| l[j * n + k] * l[j * n + k]).sum::<f64>();
        if d <= SINGULAR_PIVOT * scale {
            return Err(j);
        }
        let d = d.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let s = h[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
            l[i * n + j] = s / d;
        }
    }
    Ok(l)
}

/// Packed lower-triangular Cholesky factor of `S = A_W H^-1 A_W'`, row i at `i(i+1)/2`.
#[derive(Debug, Clone, Default)]
struct Factor {
    l: Vec<f64>,
    k: usize,
}

impl Factor {
    fn row(&self, i: usize) -> &[f64] {
        &self.l[i * (i + 1) / 2..(i + 1) * (i + 2) / 2]
    }
    fn clear(&mut self) {
        self.l.clear();
        self.k = 0;
    }
    /// `L u = v` in place.
    fn forward(&self, v: &mut [f64]) {
        for i in 0..self.k {
            let row = self.row(i);
            let s: f64 = row[..i].iter().zip(&v[..i]).map(|(a, b)| a * b).sum();
            v[i] = (v[i] - s) / row[i];
        }
    }
    /// `L' w = u` in place.
    fn backward(&self, v: &mut [f64]) {
        for i in (0..self.k).rev() {
            v[i] /= self.row(i)[i];
            let vi = v[i];
            for (j, x) in v[..i].iter_mut().enumerate() {
                *x -= self.row(i)[j] * vi;
            }
        }
    }
    /// Appends the row `[l, d]`.
    fn push(&mut self, l: &[f64], d: f64) {
        self.l.extend_from_slice(&l[..self.k]);
        self.l.push(d);
        self.k += 1;
    }
    /// Deletes row and column `p`: rows below it lose their entry `p`, and the trailing
    /// factor absorbs that column by a rank-one update.
    fn remove(&mut self, p: usize, v: &mut Vec<f64>) {
        v.clear();
        let mut to = p * (p + 1) / 2;
        for i in p + 1..self.k {
            let from = i * (i + 1) / 2;
            v.push(self.l[from + p]);
            for j in 0..=i {
                if j != p {
                    self.l[to] = self.l[from + j];
                    to += 1;
                }
            }
        }
        self.k -= 1;
        self.l.truncate(self.k * (self.k + 1) / 2);
        // L33 L33' + v v' for the rows p.. of the new factor.
        for (c, col) in (p..self.k).enumerate() {
            let at = |i: usize, j: usize| i * (i + 1) / 2 + j;
            let lkk = self.l[at(col, col)];
            let r = lkk.hypot(v[c]);
            let (cs, sn) = (r / lkk, v[c] / lkk);
            self.l[at(col, col)] = r;
            for (e, i) in (col + 1..self.k).enumerate() {
                let li = &mut self.l[at(i, col)];
                *li = (*li + sn * v[c + 1 + e]) / cs;
                v[c + 1 + e] = cs * v[c + 1 + e] - sn * *li;
            }
        }
    }
}

/// The QP's fixed structure in the solver's terms.
struct Structure {
    /// `internal[v]`: the internal index of QP variable v (blocks contiguous);
    /// `external` the inverse.
    internal: Vec<usize>,
    external: Vec<usize>,
    blocks: Vec<Block>,
    /// The rows in CSR over internal indices, sorted by column.
    row_start: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    row_norm: Vec<f64>,
    /// Blocks a row touches, and the rows touching a block.
    row_blocks: Vec<Vec<usize>>,
    block_rows: Vec<Vec<usize>>,
}

impl Structure {
    fn row(&self, r: usize) -> (&[usize], &[f64]) {
        let span = self.row_start[r]..self.row_start[r + 1];
        (&self.col[span.clone()], &self.val[span])
    }
    fn dot(&self, r: usize, v: &[f64]) -> f64 {
        let (col, val) = self.row(r);
        col.iter().zip(val).map(|(&c, &a)| a * v[c]).sum()
    }
    fn range(&self, b: usize) -> std::ops::Range<usize> {
        self.blocks[b].start..self.blocks[b].start + self.blocks[b].size
    }
    /// `y = H^-1 a_r` on the blocks row r touches (y is zero elsewhere and stays so).
    fn solve_row(&self, r: usize, y: &mut [f64]) {
        let (col, val) = self.row(r);
        for (&c, &a) in col.iter().zip(val) {
            y[c] = a;
        }
        for &b in &self.row_blocks[r] {
            let range = self.range(b);
            self.blocks[b].solve(&mut y[range]);
        }
    }
    /// Copies `v` on row r's blocks into `out`, then zeroes them in `v`.
    fn take_blocks(&self, r: usize, v: &mut [f64], out: &mut Vec<f64>) {
        out.clear();
        for &b in &self.row_blocks[r] {
            let range = self.range(b);
            out.extend_from_slice(&v[range.clone()]);
            v[range].iter_mut().for_each(|x| *x = 0.0);
        }
    }
    /// `v += scale * y_r` for a stored `H^-1 a_r` (as [`Structure::take_blocks`] wrote it).
    fn add_blocks(&self, r: usize, scale: f64, y: &[f64], v: &mut [f64]) {
        let mut at = 0;
        for &b in &self.row_blocks[r] {
            let range = self.range(b);
            let len = range.len();
            v[range].iter_mut().zip(&y[at..at + len]).for_each(|(x, y)| *x += scale * y);
            at += len;
        }
    }
}

/// Groups the variables into the connected components of H's off-diagonal pattern:
/// `internal[v]` numbers them component by component (each in its first variable's order).
fn blocks_of(p: &Triplets, n: usize) -> (Vec<usize>, Vec<std::ops::Range<usize>>) {
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut parent: Vec<usize> = (0..n).collect();
    for ((&r, &c), &v) in p.rows.iter().zip(&p.cols).zip(&p.vals) {
        if r != c && v != 0.0 {
            let (a, b) = (root(&mut parent, r), root(&mut parent, c));
            // The smaller index stays the root, so a root is its component's first variable.
            parent[a.max(b)] = a.min(b);
        }
    }
    let roots: Vec<usize> = (0..n).map(|i| root(&mut parent, i)).collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| (roots[i], i));
    let mut internal = vec![0; n];
    let mut ranges: Vec<std::ops::Range<usize>> = Vec::new();
    for (k, &v) in order.iter().enumerate() {
        internal[v] = k;
        match ranges.last_mut() {
            Some(r) if roots[order[r.start]] == roots[v] => r.end = k + 1,
            _ => ranges.push(k..k + 1),
        }
    }
    (internal, ranges)
}

/// The dual active-set backend, set up for one QP structure.
pub struct ActiveSetBackend {
    settings: ActiveSetSettings,
    structure: Structure,
    state: State,
}

/// What a solve works on, kept to reuse its memory and, for the warm start, the active set.
#[derive(Default)]
struct State {
    x0: Vec<f64>,
    x: Vec<f64>,
    /// `b - A x`.
    slack: Vec<f64>,
    active: Vec<usize>,
    lambda: Vec<f64>,
    in_active: Vec<bool>,
    /// `H^-1 a_j` of the active rows, over the blocks each row touches.
    ys: Vec<Vec<f64>>,
    spare: Vec<Vec<f64>>,
    factor: Factor,
    /// Dense scratch vectors over the variables, zero outside their use.
    y: Vec<f64>,
    z: Vec<f64>,
    touched: Vec<usize>,
    block_mark: Vec<bool>,
    row_mark: Vec<bool>,
    u: Vec<f64>,
    r: Vec<f64>,
    removed: Vec<f64>,
    out: Vec<f64>,
}

impl ActiveSetBackend {
    /// The backend for `qp`'s structure, or why it does not apply.
    pub fn new(qp: &Qp, settings: ActiveSetSettings) -> Result<Self, NotApplicable> {
        if qp.n_eq > 0 {
            return Err(NotApplicable::Equalities(qp.n_eq));
        }
        let n = qp.p.shape.0;
        let (internal, ranges) = blocks_of(&qp.p, n);
        let mut external = vec![0; n];
        for (v, &i) in internal.iter().enumerate() {
            external[i] = v;
        }
        let mut block_of = vec![0; n];
        for (b, r) in ranges.iter().enumerate() {
            block_of[r.clone()].iter_mut().for_each(|x| *x = b);
        }
        let mut dense: Vec<Vec<f64>> = ranges.iter().map(|r| vec![0.0; r.len() * r.len()]).collect();
        for ((&r, &c), &v) in qp.p.rows.iter().zip(&qp.p.cols).zip(&qp.p.vals) {
            let (ri, ci) = (internal[r], internal[c]);
            let b = block_of[ri];
            let (start, size) = (ranges[b].start, ranges[b].len());
            let (i, j) = (ri - start, ci - start);
            dense[b][i * size + j] += v;
            if i != j {
                dense[b][j * size + i] += v;
            }
        }

        // Rows in CSR, duplicates summed, columns internal and sorted.
        let m = qp.n_ineq;
        let mut entries: Vec<Vec<(usize, f64)>> = vec![Vec::new(); m];
        for ((&r, &c), &v) in qp.a.rows.iter().zip(&qp.a.cols).zip(&qp.a.vals) {
            entries[r].push((internal[c], v));
        }
        let (mut row_start, mut col, mut val) = (vec![0], Vec::new(), Vec::new());
        let mut row_blocks = Vec::with_capacity(m);
        let mut block_rows = vec![Vec::new(); ranges.len()];
        for (r, e) in entries.iter_mut().enumerate() {
            merge_terms(e);
            let mut touched: Vec<usize> = e.iter().map(|t| block_of[t.0]).collect();
            touched.dedup();
            for &b in &touched {
                block_rows[b].push(r);
            }
            row_blocks.push(touched);
            col.extend(e.iter().map(|t| t.0));
            val.extend(e.iter().map(|t| t.1));
            row_start.push(col.len());
        }
        let row_norm = (0..m).map(|r| val[row_start[r]..row_start[r + 1]].iter().map(|a| a * a).sum::<f64>().sqrt()).collect();

        let mut blocks = Vec::with_capacity(ranges.len());
        for (b, (range, h)) in ranges.iter().zip(dense).enumerate() {
            let size = range.len();
            let block = match cholesky(&h, size) {
                Ok(chol) => Block { start: range.start, size, chol, semidefinite: None },
                Err(pivot) => {
                    if !block_rows[b].is_empty() {
                        return Err(NotApplicable::Singular(external[range.start + pivot]));
                    }
                    let scale = (0..size).map(|i| h[i * size + i].abs()).fold(1.0, f64::max);
                    let mut regularized = h.clone();
                    (0..size).for_each(|i| regularized[i * size + i] += 10.0 * SINGULAR_PIVOT * scale);
                    // Still no factor: H is not even semidefinite there (the QP is not convex).
                    let chol = cholesky(&regularized, size).map_err(|p| NotApplicable::Singular(external[range.start + p]))?;
                    Block { start: range.start, size, chol, semidefinite: Some(h) }
                }
            };
            blocks.push(block);
        }
        let structure = Structure { internal, external, blocks, row_start, col, val, row_norm, row_blocks, block_rows };
        let state = State {
            x0: vec![0.0; n],
            x: vec![0.0; n],
            slack: vec![0.0; m],
            in_active: vec![false; m],
            y: vec![0.0; n],
            z: vec![0.0; n],
            block_mark: vec![false; structure.blocks.len()],
            row_mark: vec![false; m],
            out: vec![0.0; n],
            ..State::default()
        };
        Ok(Self { settings, structure, state })
    }

    /// Rows of the active set at the last solve, in the QP's row order of inequalities.
    pub fn active_rows(&self) -> &[usize] {
        &self.state.active
    }
}

impl QpBackend for ActiveSetBackend {
    fn solve(&mut self, qp: &Qp) -> Result<BackendSolution<'_>, MpcError> {
        let (status, iterations) = solve(&self.structure, &self.settings, &mut self.state, &qp.q, &qp.b);
        let st = &mut self.state;
        for (v, &i) in self.structure.internal.iter().enumerate() {
            st.out[v] = st.x[i];
        }
        Ok(BackendSolution { status, x: &st.out, iterations })
    }
}

/// The most violated row outside the active set (by distance), if any row is violated.
/// `Err(())`: a row without variables is violated, which nothing can repair.
fn most_violated(s: &Structure, settings: &ActiveSetSettings, st: &State, b: &[f64]) -> Result<Option<usize>, ()> {
    let mut best: Option<(usize, f64)> = None;
    for (r, &slack) in st.slack.iter().enumerate() {
        if st.in_active[r] || -slack <= settings.tol_feas * (1.0 + b[r].abs()) {
            continue;
        }
        if s.row_norm[r] == 0.0 {
            return Err(());
        }
        let distance = -slack / s.row_norm[r];
        if best.is_none_or(|(_, d)| distance > d) {
            best = Some((r, distance));
        }
    }
    Ok(best.map(|(r, _)| r))
}

/// `slack = b - A x` over every row.
fn all_slacks(s: &Structure, st: &mut State, b: &[f64]) {
    for (r, slack) in st.slack.iter_mut().enumerate() {
        *slack = b[r] - s.dot(r, &st.x);
    }
}

/// The multipliers of the active rows' equality problem: `lambda = S^-1 (A_W x0 - b_W)`.
fn multipliers(s: &Structure, st: &mut State, b: &[f64]) {
    st.lambda.clear();
    st.lambda.extend(st.active.iter().map(|&r| s.dot(r, &st.x0) - b[r]));
    st.factor.forward(&mut st.lambda);
    st.factor.backward(&mut st.lambda);
}

/// The point of those multipliers, `x = x0 - Y_W lambda`, and every slack.
fn point(s: &Structure, st: &mut State, b: &[f64]) {
    st.x.copy_from_slice(&st.x0);
    for ((&r, y), &l) in st.active.iter().zip(&st.ys).zip(&st.lambda) {
        s.add_blocks(r, -l, y, &mut st.x);
    }
    all_slacks(s, st, b);
}

/// Re-forms the active rows' equality problem from `x0`: multipliers, point and slacks.
fn refresh(s: &Structure, st: &mut State, b: &[f64]) {
    multipliers(s, st, b);
    point(s, st, b);
}

/// Removes the active row at position `k`.
fn drop_active(st: &mut State, k: usize) {
    st.factor.remove(k, &mut st.removed);
    let r = st.active.remove(k);
    st.in_active[r] = false;
    st.lambda.remove(k);
    st.spare.push(st.ys.remove(k));
}

/// `y = H^-1 a_p` into `st.y`, `u = A_W y` for the active rows, `l = L^-1 u` (kept in
/// `st.u`) and `r = S^-1 u` into `st.r`. Returns `a_p' y` and the pivot
/// `d^2 = a_p' y - l' l` that appending `p` to S's factor would take.
fn project(s: &Structure, st: &mut State, p: usize) -> (f64, f64) {
    s.solve_row(p, &mut st.y);
    st.u.clear();
    st.u.extend(st.active.iter().map(|&r| s.dot(r, &st.y)));
    st.factor.forward(&mut st.u);
    st.r.clear();
    st.r.extend_from_slice(&st.u);
    st.factor.backward(&mut st.r);
    let ay = s.dot(p, &st.y);
    (ay, ay - st.u.iter().map(|l| l * l).sum::<f64>())
}

/// Makes row `p` active with the factor row `l = st.u` and pivot `d`; `st.y` holds
/// `H^-1 a_p` and is zeroed.
fn append(s: &Structure, st: &mut State, p: usize, d: f64, lambda: f64) {
    st.factor.push(&st.u, d);
    let mut y = st.spare.pop().unwrap_or_default();
    s.take_blocks(p, &mut st.y, &mut y);
    st.ys.push(y);
    st.active.push(p);
    st.lambda.push(lambda);
    st.in_active[p] = true;
}

/// The warm start: the previous active rows that are independent, minus those whose
/// multipliers of the equality problem are negative, as the starting dual-feasible point
/// (its multipliers computed; its point not yet).
fn warm_start(s: &Structure, st: &mut State, b: &[f64], previous: &[usize]) {
    for &p in previous {
        let (ay, d2) = project(s, st, p);
        if d2 > DEPENDENT * ay {
            append(s, st, p, d2.sqrt(), 0.0);
        } else {
            st.y.iter_mut().for_each(|x| *x = 0.0);
        }
    }
    loop {
        multipliers(s, st, b);
        let most_negative = st.lambda.iter().enumerate().filter(|(_, l)| **l < 0.0).min_by(|a, b| a.1.total_cmp(b.1)).map(|(k, _)| k);
        match most_negative {
            Some(k) => drop_active(st, k),
            None => break,
        }
    }
}

/// One solve: status and the number of active-set changes.
fn solve(s: &Structure, settings: &ActiveSetSettings, st: &mut State, q: &[f64], b: &[f64]) -> (SolveStatus, u32) {
    // The unconstrained minimizer x0 = -H^-1 q.
    for (v, &i) in s.internal.iter().enumerate() {
        st.x0[i] = -q[v];
    }
    for block in &s.blocks {
        let range = block.start..block.start + block.size;
        block.solve(&mut st.x0[range.clone()]);
        if let Some(h) = &block.semidefinite {
            // Unbounded below unless q lies in H's range: H x0 + q must vanish.
            let x = &st.x0[range.clone()];
            let n = block.size;
            let (mut residual, mut norm) = (0.0f64, 0.0f64);
            for i in 0..n {
                let qi = -(0..n).map(|j| h[i * n + j] * x[j]).sum::<f64>();
                let v = s.external[block.start + i];
                residual = residual.max((qi - q[v]).abs());
                norm = norm.max(q[v].abs());
            }
            if residual > 1e-6 * (1.0 + norm) {
                return (SolveStatus::Infeasible, 0);
            }
        }
    }
    let previous = if settings.warm_start { std::mem::take(&mut st.active) } else { Vec::new() };
    st.active.clear();
    st.lambda.clear();
    st.factor.clear();
    st.in_active.iter_mut().for_each(|a| *a = false);
    st.spare.append(&mut st.ys);
    st.x.copy_from_slice(&st.x0);
    if !previous.is_empty() {
        warm_start(s, st, b, &previous);
        point(s, st, b);
    } else {
        all_slacks(s, st, b);
    }
    let mut iterations = 0u32;
    loop {
        let p = match most_violated(s, settings, st, b) {
            Err(()) => return (SolveStatus::Infeasible, iterations),
            Ok(Some(p)) => p,
            Ok(None) => {
                // Converged: recompute the point exactly from the active set, then check.
                refresh(s, st, b);
                match most_violated(s, settings, st, b) {
                    Ok(None) => return (SolveStatus::Solved, iterations),
                    Err(()) => return (SolveStatus::Infeasible, iterations),
                    Ok(Some(p)) => p,
                }
            }
        };
        let mut lambda_p = 0.0;
        loop {
            iterations += 1;
            if iterations > settings.max_iter {
                st.y.iter_mut().for_each(|x| *x = 0.0);
                return (SolveStatus::MaxIterations, iterations);
            }
            let (ay, d2) = project(s, st, p);
            // z = H^-1 a_p - Y_W r on the blocks of p and of the active rows.
            for &b in &s.row_blocks[p] {
                st.block_mark[b] = true;
                st.touched.push(b);
            }
            st.z.iter_mut().zip(&st.y).for_each(|(z, y)| *z = *y);
            for ((&r, y), &rk) in st.active.iter().zip(&st.ys).zip(&st.r) {
                for &b in &s.row_blocks[r] {
                    if !st.block_mark[b] {
                        st.block_mark[b] = true;
                        st.touched.push(b);
                    }
                }
                s.add_blocks(r, -rk, y, &mut st.z);
            }
            let dependent = d2 <= DEPENDENT * ay;
            let az = s.dot(p, &st.z);
            let full = if dependent || az <= 0.0 { f64::INFINITY } else { -st.slack[p] / az };
            let (mut partial, mut leaving) = (f64::INFINITY, None);
            for (k, (&l, &rk)) in st.lambda.iter().zip(&st.r).enumerate() {
                if rk > 0.0 && l / rk < partial {
                    (partial, leaving) = (l / rk, Some(k));
                }
            }
            let t = full.min(partial);
            if !t.is_finite() {
                st.y.iter_mut().for_each(|x| *x = 0.0);
                clear_z(s, st);
                return (SolveStatus::Infeasible, iterations);
            }
            if full.is_finite() {
                for &b in &st.touched {
                    let range = s.range(b);
                    st.x[range.clone()].iter_mut().zip(&st.z[range]).for_each(|(x, z)| *x -= t * z);
                }
                for &b in &st.touched {
                    for &r in &s.block_rows[b] {
                        if !st.row_mark[r] {
                            st.row_mark[r] = true;
                            st.slack[r] += t * s.dot(r, &st.z);
                        }
                    }
                }
                for &b in &st.touched {
                    for &r in &s.block_rows[b] {
                        st.row_mark[r] = false;
                    }
                }
            }
            st.lambda.iter_mut().zip(&st.r).for_each(|(l, r)| *l -= t * r);
            lambda_p += t;
            clear_z(s, st);
            if full <= partial {
                append(s, st, p, d2.sqrt(), lambda_p);
                break;
            }
            st.y.iter_mut().for_each(|x| *x = 0.0);
            drop_active(st, leaving.expect("a partial step has a leaving row"));
        }
    }
}

/// Zeroes `z` on the blocks it touched, and forgets them.
fn clear_z(s: &Structure, st: &mut State) {
    for &b in &st.touched {
        let range = s.range(b);
        st.z[range].iter_mut().for_each(|x| *x = 0.0);
        st.block_mark[b] = false;
    }
    st.touched.clear();
}
