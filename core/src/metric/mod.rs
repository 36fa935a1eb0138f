//! The DexDeform score (docs/reference.md, "Score"): the debiased Sinkhorn divergence between the current
//! and the goal particles, and the normalized improvement it gives over an episode.

pub mod sinkhorn;

pub use sinkhorn::{sinkhorn_divergence, sinkhorn_with_gradient, subsample, SinkhornError, SinkhornParams};

/// The paper's score of an episode: `(d₀ − d_T) / d₀`, clamped at 0, where `d₀` and `d_T` are the
/// distances (Sinkhorn divergences, metres) from the initial and the final shape to the goal.
///
/// A distance below 0 (the divergence's rounding noise around 0) counts as 0. When `d₀` is 0 the
/// shape already was at the goal and nothing could be improved: the score is 0. NaN in, NaN out.
#[derive(Clone, Copy, Debug, PartialEq, PartialOrd, serde::Serialize, serde::Deserialize)]
pub struct NormalizedImprovement(pub f64);

impl NormalizedImprovement {
    /// The improvement from initial distance `d0` to final distance `dt` (same units).
    pub fn new(d0: f64, dt: f64) -> Self {
        if d0.is_nan() || dt.is_nan() {
            return Self(f64::NAN);
        }
        let d0 = if d0 > 0.0 { d0 } else { 0.0 };
        let dt = if dt > 0.0 { dt } else { 0.0 };
        if d0 == 0.0 {
            return Self(0.0);
        }
        let v = (d0 - dt) / d0;
        Self(if v > 0.0 { v } else { 0.0 })
    }

    /// The value, in [0, 1].
    pub fn value(self) -> f64 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::NormalizedImprovement as NI;

    #[test]
    fn normalized_improvement_edge_cases() {
        assert_eq!(NI::new(2.0, 0.5).value(), 0.75);
        assert_eq!(NI::new(2.0, 2.0).value(), 0.0);
        // Getting worse is clamped at 0.
        assert_eq!(NI::new(1.0, 3.0).value(), 0.0);
        // Reaching the goal exactly, or a slightly negative divergence, scores 1.
        assert_eq!(NI::new(1.0, 0.0).value(), 1.0);
        assert_eq!(NI::new(1.0, -1e-12).value(), 1.0);
        // Already at the goal: nothing to improve.
        assert_eq!(NI::new(0.0, 0.0).value(), 0.0);
        assert_eq!(NI::new(0.0, 0.3).value(), 0.0);
        assert_eq!(NI::new(-1e-12, 0.3).value(), 0.0);
        assert!(NI::new(f64::NAN, 0.3).value().is_nan());
        assert!(NI::new(1.0, f64::NAN).value().is_nan());
    }
}
