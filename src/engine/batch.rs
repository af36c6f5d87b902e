//! The scheduler's three batched model calls, in one place: a prefill over several
//! observations ([`Policy::prefill_batch`]), one Euler step over rows of several contexts,
//! each at its own time ([`Policy::euler_step`]), and one critic pass over pairs of several
//! contexts ([`Critic::compare_groups`]). Here the scheduler's own row state (it outlives
//! any borrow of its contexts) meets the model's borrowed groups.

use candle_core::Tensor;

use super::clutch::Round;
use crate::model::critic::{Critic, CriticContext, CriticGroup};
use crate::model::{Guidance, ModelError, Policy, PrefixContext, PreparedObservation, StepGroup};

/// Rows of one context at Euler step `k` of `steps`.
pub(crate) struct StepRows<'a> {
    pub ctx: &'a PrefixContext,
    /// `[n, H, max_action_dim]`, advanced in place.
    pub x: &'a mut Tensor,
    pub k: usize,
    pub steps: usize,
    /// Real-time chunking guidance of the rows' request.
    pub guidance: Option<&'a Guidance>,
}

/// One Euler step for every group in one pass through the expert. The scheduler counts
/// the steps itself (its `k`); only `x` is written back.
pub(crate) fn euler_step(policy: &Policy, rows: &mut [StepRows<'_>]) -> Result<(), ModelError> {
    let mut groups: Vec<StepGroup<'_>> = rows
        .iter()
        .map(|r| StepGroup {
            ctx: r.ctx,
            // A handle to the same storage: the step replaces it, nothing is copied.
            x: r.x.clone(),
            k: r.k,
            steps: r.steps,
            guidance: r.guidance,
        })
        .collect();
    policy.euler_step(&mut groups)?;
    for (r, g) in rows.iter_mut().zip(groups) {
        *r.x = g.x;
    }
    Ok(())
}

/// The contexts of several observations, in order, from one batched prefill.
pub(crate) fn prefill(
    policy: &Policy,
    obs: &[&PreparedObservation],
    keep_hidden: bool,
) -> Result<Vec<PrefixContext>, ModelError> {
    policy.prefill_batch(obs, keep_hidden)
}

/// Critic probabilities for each context's round of pairs (normalized chunks): the
/// symmetric rounds in one pass, the one-sided ones in another (a pass is symmetric or not
/// as a whole).
pub(crate) fn compare(
    critic: &Critic,
    groups: &[(&CriticContext, &Round)],
) -> Result<Vec<Vec<f32>>, ModelError> {
    let mut out: Vec<Vec<f32>> = vec![Vec::new(); groups.len()];
    for symmetric in [true, false] {
        let (index, part): (Vec<usize>, Vec<CriticGroup<'_>>) = groups
            .iter()
            .enumerate()
            .filter(|(_, (_, round))| round.symmetric == symmetric)
            .map(|(i, &(ctx, round))| {
                let (a, b, n) = (round.a.as_slice(), round.b.as_slice(), round.pairs);
                (i, CriticGroup { ctx, a, b, n })
            })
            .unzip();
        if part.is_empty() {
            continue;
        }
        for (i, p) in index
            .into_iter()
            .zip(critic.compare_groups(&part, symmetric)?)
        {
            out[i] = p;
        }
    }
    Ok(out)
}
