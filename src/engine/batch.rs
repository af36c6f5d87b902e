//! The scheduler's three batched model calls, in one place: a prefill over several
//! observations, one Euler step over rows of several contexts (each with its own time),
//! and one critic pass over pairs of several contexts.

use candle_core::Tensor;

use crate::model::critic::{Critic, CriticContext};
use crate::model::{ModelError, Policy, PrefixContext, PreparedObservation};

/// Rows of one context at Euler step `k` of `steps`.
pub(crate) struct StepRows<'a> {
    pub ctx: &'a PrefixContext,
    /// `[n, H, max_action_dim]`, advanced in place.
    pub x: &'a mut Tensor,
    pub k: usize,
    pub steps: usize,
}

/// One Euler step for every group, as `Policy::sample` takes them (LeRobot's
/// `dt = -1/steps`, `t = 1 + k dt`).
pub(crate) fn euler_step(policy: &Policy, groups: &mut [StepRows<'_>]) -> Result<(), ModelError> {
    for g in groups.iter_mut() {
        let dt = -1.0f64 / g.steps as f64;
        let dt32 = dt as f32 as f64;
        let t = (1.0 + g.k as f64 * dt) as f32;
        let v = policy.velocity(g.ctx, g.x, t)?;
        *g.x = (&*g.x + (v * dt32)?)?;
    }
    Ok(())
}

/// One prefill per observation, in order.
pub(crate) fn prefill(
    policy: &Policy,
    obs: &[&PreparedObservation],
    keep_hidden: bool,
) -> Result<Vec<PrefixContext>, ModelError> {
    obs.iter()
        .map(|o| policy.prefill_with(o, keep_hidden))
        .collect()
}

/// One context's pairs for the critic: `(context, a, b, n, symmetric)`, normalized chunks.
pub(crate) type PairGroup<'a> = (&'a CriticContext, &'a [f32], &'a [f32], usize, bool);

/// Critic probabilities for each group's pairs.
pub(crate) fn compare(
    critic: &Critic,
    groups: &[PairGroup<'_>],
) -> Result<Vec<Vec<f32>>, ModelError> {
    groups
        .iter()
        .map(|(ctx, a, b, n, symmetric)| critic.compare(ctx, a, b, *n, *symmetric))
        .collect()
}
