//! The solutions of a minimal problem (five-point E, seven-point F) on the stack: a
//! solver that runs hundreds of thousands of times in a robust search allocates nothing.

use nalgebra::Matrix3;

/// At most `N` matrices of one minimal sample, each of unit Frobenius norm.
#[derive(Debug, Clone, Copy)]
pub struct MinimalSolutions<const N: usize> {
    matrices: [Matrix3<f64>; N],
    len: usize,
}

impl<const N: usize> MinimalSolutions<N> {
    /// No solutions yet.
    pub(crate) fn new() -> Self {
        Self {
            matrices: [Matrix3::zeros(); N],
            len: 0,
        }
    }

    /// The solutions found (none for a degenerate sample).
    pub fn as_slice(&self) -> &[Matrix3<f64>] {
        &self.matrices[..self.len]
    }

    /// Adds `m` unless it holds a non-finite value or `N` solutions are held already
    /// (the solvers' bounds say that cannot happen).
    pub(crate) fn push(&mut self, m: Matrix3<f64>) {
        if self.len < N && m.iter().all(|v| v.is_finite()) {
            self.matrices[self.len] = m;
            self.len += 1;
        }
    }
}
