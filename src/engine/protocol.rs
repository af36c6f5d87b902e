//! What the front of the engine and the model thread say to each other: the jobs
//! ([`Command`], in an [`Envelope`] with the caller's span, deadline and tenant), their
//! answers and the time each stage took, and the prefix context as the store keeps it.

use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use tokio::sync::oneshot;
use tracing::Span;

use super::clutch::ActPlan;
use super::error::EngineError;
use super::request::Noise;
use super::rtc::Rtc;
use super::types::{Deliberation, Timing, WorkerStats};
use crate::model::critic::{Critic, CriticContext};
use crate::model::{Policy, PrefixContext, PreparedObservation};

/// Where a job's answer goes: one channel type for every kind of job.
pub(crate) type Reply = oneshot::Sender<Result<Answer, EngineError>>;

/// A job for the model thread.
pub(crate) enum Command {
    /// Prefill one (preprocessed) observation.
    Prefill {
        obs: PreparedObservation,
        preprocess_us: u64,
    },
    /// Draw `n` chunks from a context with `steps` Euler steps.
    Sample {
        ctx: Arc<StoredContext>,
        n: usize,
        steps: usize,
        noise: Noise,
        rtc: Option<Rtc>,
    },
    /// Preprocess, prefill once and run the clutch plan on that one context; with `keep`
    /// the context is handed back for the store.
    Act {
        obs: PreparedObservation,
        preprocess_us: u64,
        steps: usize,
        noise: Noise,
        plan: ActPlan,
        keep: bool,
        rtc: Option<Rtc>,
    },
    /// Critic `p(a_k > b_k)` for `n` pairs of real-unit chunks `[n, H, action_dim]`.
    Compare {
        ctx: Arc<StoredContext>,
        a: Vec<f32>,
        b: Vec<f32>,
        n: usize,
        symmetric: bool,
    },
}

/// A prefix context as the store holds it, with the critic's per-context part built
/// lazily, at most once, on the model thread.
pub(crate) struct StoredContext {
    pub ctx: PrefixContext,
    critic: OnceLock<CriticContext>,
}

impl StoredContext {
    pub(crate) fn new(ctx: PrefixContext) -> Self {
        StoredContext {
            ctx,
            critic: OnceLock::new(),
        }
    }

    /// The critic's context features, built on first use. Only the model thread calls
    /// this, so two builds never race; a failed build is not cached.
    pub(crate) fn critic_context(
        &self,
        critic: &Critic,
        policy: &Policy,
        stats: &WorkerStats,
    ) -> Result<&CriticContext, EngineError> {
        if let Some(c) = self.critic.get() {
            return Ok(c);
        }
        let built = critic.context(policy, &self.ctx)?;
        stats
            .critic_context_builds
            .store(critic.context_builds(), Ordering::Relaxed);
        Ok(self.critic.get_or_init(|| built))
    }

    /// The critic's context features, if built.
    pub(crate) fn built_critic_context(&self) -> Option<&CriticContext> {
        self.critic.get()
    }
}

/// The answer of a job, one variant per [`Command`].
pub(crate) enum Answer {
    Prefilled(Prefilled),
    Sampled(Sampled),
    Acted(Acted),
    Compared(Compared),
}

/// Each answer type out of an [`Answer`]: [`super::worker::Slot::call`] asks for the one its
/// command gets.
macro_rules! answer_of {
    ($($kind:ident),*) => {$(
        impl TryFrom<Answer> for $kind {
            type Error = EngineError;
            fn try_from(answer: Answer) -> Result<Self, EngineError> {
                match answer {
                    Answer::$kind(a) => Ok(a),
                    _ => Err(EngineError::Internal(concat!(
                        "the model thread answered a job that expects ", stringify!($kind),
                        " with another kind of answer"
                    ).into())),
                }
            }
        }
    )*};
}
answer_of!(Prefilled, Sampled, Acted, Compared);

/// A prefilled context, not yet stored.
pub(crate) struct Prefilled {
    pub ctx: Arc<StoredContext>,
    pub timing: Timing,
}

/// Drawn chunks, `[n, H, action_dim]` both normalized and in real units.
pub(crate) struct Sampled {
    pub normalized: Vec<f32>,
    pub actions: Vec<f32>,
    /// DTW of the first two normalized chunks; 0 when `n < 2`.
    pub uncertainty: f32,
    pub timing: Timing,
}

/// Critic probabilities for pairs, in pair order.
pub(crate) struct Compared {
    pub p: Vec<f32>,
    pub timing: Timing,
}

/// The answer of an Act job: one chosen chunk `[H, action_dim]` in robot units and the
/// clutch's report on it.
pub(crate) struct Acted {
    pub actions: Vec<f32>,
    pub deliberation: Deliberation,
    pub timing: Timing,
    /// The prefix context, when the job was asked to keep it (for the store).
    pub kept: Option<Arc<StoredContext>>,
}

pub(crate) struct Envelope {
    pub cmd: Command,
    pub reply: Reply,
    pub span: Span,
    pub enqueued: Instant,
    pub deadline: Option<Instant>,
    /// Whose share of the model it uses (`Caller::tenant`): the scheduler serves each
    /// caller's oldest work before anyone's second.
    pub tenant: Arc<str>,
}

/// What the scheduler needs of a job's caller: its deadline and whose share it uses.
pub(crate) struct Whose {
    pub deadline: Option<Instant>,
    pub tenant: Arc<str>,
}

pub(crate) fn deadline_exceeded() -> EngineError {
    EngineError::DeadlineExceeded(
        "the request's deadline passed before the model got to it; the work was skipped \
         (allow more time, or lower num_candidates / num_steps)"
            .into(),
    )
}

pub(crate) fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = panic.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = panic.downcast_ref::<String>() {
        s.clone()
    } else {
        "(non-string panic payload)".to_owned()
    }
}
