//! The reference QP backend: Clarabel's interior-point solver, set up once per problem
//! shape and reused with new data (`update_q`, `update_b`); Clarabel cannot warm-start.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use super::qp::{Qp, Triplets};
use super::{BackendSolution, MpcError, QpBackend, SolveStatus, SolverParams};

/// Clarabel set up for one QP structure.
pub struct ClarabelBackend {
    solver: DefaultSolver<f64>,
}

fn csc(t: &Triplets) -> CscMatrix<f64> {
    CscMatrix::new_from_triplets(t.shape.0, t.shape.1, t.rows.clone(), t.cols.clone(), t.vals.clone())
}

fn settings(s: &SolverParams) -> DefaultSettings<f64> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(s.max_iter)
        .tol_gap_abs(s.tol_gap_abs)
        .tol_gap_rel(s.tol_gap_rel)
        .tol_feas(s.tol_feas)
        .iterative_refinement_enable(s.iterative_refinement)
        .max_step_fraction(s.max_step_fraction)
        // Data updates (update_b) are refused once presolve has reshaped the problem.
        .presolve_enable(false)
        .build()
        .expect("validated settings")
}

impl ClarabelBackend {
    /// Clarabel for `qp`'s structure (its current q and b may be placeholders).
    pub fn new(qp: &Qp, solver: &SolverParams) -> Result<Self, MpcError> {
        let cones = [SupportedConeT::ZeroConeT(qp.n_eq), SupportedConeT::NonnegativeConeT(qp.n_ineq)];
        let solver = DefaultSolver::new(&csc(&qp.p), &qp.q, &csc(&qp.a), &qp.b, &cones, settings(solver)).map_err(|e| MpcError::Setup(e.to_string()))?;
        Ok(Self { solver })
    }
}

impl QpBackend for ClarabelBackend {
    fn solve(&mut self, qp: &Qp) -> Result<BackendSolution<'_>, MpcError> {
        self.solver.update_q(&qp.q).map_err(|e| MpcError::Setup(e.to_string()))?;
        self.solver.update_b(&qp.b).map_err(|e| MpcError::Setup(e.to_string()))?;
        self.solver.solve();
        let sol = &self.solver.solution;
        let status = match sol.status {
            SolverStatus::Solved => SolveStatus::Solved,
            SolverStatus::AlmostSolved => SolveStatus::AlmostSolved,
            SolverStatus::MaxIterations | SolverStatus::MaxTime => SolveStatus::MaxIterations,
            SolverStatus::PrimalInfeasible | SolverStatus::DualInfeasible | SolverStatus::AlmostPrimalInfeasible | SolverStatus::AlmostDualInfeasible => {
                SolveStatus::Infeasible
            }
            _ => SolveStatus::NumericalError,
        };
        Ok(BackendSolution { status, x: &sol.x, iterations: sol.iterations })
    }
}
