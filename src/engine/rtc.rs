//! Real-time chunking requests (`docs/RTC.md`): the rules of an `rtc` and the inference
//! delay a robot stream is estimated to have. The guidance itself is the model's
//! ([`crate::model::Guidance`], LeRobot 0.6.1's `RTCProcessor`); here is what a request may
//! ask of it.
//!
//! The left-over is the part of the previous chunk the robot has not executed yet:
//! `prev_chunk[executed_steps..]`, `L' = L - executed_steps` steps. The new chunk's first
//! `inference_delay` steps are executed while it is computed, so the robot drops them.

use std::collections::VecDeque;
use std::time::Duration;

use super::chunk::{check_chunk, ChunkHorizon, ChunkInput};
use super::error::EngineError;
use super::fields::{ChunkPart, Field, FieldNames, RtcPart};
use super::types::EngineInfo;
use super::types::RtcReport;
use crate::model::{RtcConfig, RtcSchedule};

/// `execution_horizon` when a request gives 0 (LeRobot's default).
pub const DEFAULT_EXECUTION_HORIZON: usize = 10;
/// `max_guidance_weight` when a request gives none (LeRobot's default).
pub const DEFAULT_MAX_GUIDANCE_WEIGHT: f32 = 10.0;
/// Step latencies a stream's delay estimate looks back over (LeRobot's `LatencyTracker`).
pub const LATENCY_WINDOW: usize = 100;

/// RTC settings as a client gives them (`None` and zeros: the defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct RtcOptions {
    /// The previous chunk `[L, action_dim]`, robot units (`horizon` holds `L`). `None` on a
    /// robot stream: the chunk the stream was last answered (the front end fills it in).
    pub prev_chunk: Option<ChunkInput>,
    pub inference_delay: Option<usize>,
    /// 0 = [`DEFAULT_EXECUTION_HORIZON`].
    pub execution_horizon: usize,
    pub schedule: RtcSchedule,
    pub max_guidance_weight: Option<f32>,
    pub executed_steps: usize,
    /// The robot's control period in seconds (0 = unknown): for the stream's delay estimate.
    pub control_period_s: f32,
}

impl Default for RtcOptions {
    fn default() -> Self {
        RtcOptions {
            prev_chunk: None,
            inference_delay: None,
            execution_horizon: 0,
            schedule: RtcSchedule::Linear,
            max_guidance_weight: None,
            executed_steps: 0,
            control_period_s: 0.0,
        }
    }
}

/// Validated RTC for one request: a left-over of `1..=horizon` finite steps of the model's
/// action dim, a delay within it, a positive finite weight cap.
#[derive(Debug, Clone, PartialEq)]
pub struct Rtc {
    /// `[len, action_dim]`, robot units (the model normalizes it).
    pub(crate) left_over: Vec<f32>,
    pub(crate) len: usize,
    pub(crate) config: RtcConfig,
}

impl Rtc {
    /// Checks `opts`; `opts.prev_chunk` is required (a stream fills in its last answer
    /// before this), and a missing `inference_delay` is 0.
    pub fn new(
        opts: RtcOptions,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<Self, EngineError> {
        let bad = |part, rule: String| EngineError::invalid(names.name(Field::Rtc(part)), rule);
        let RtcOptions {
            prev_chunk,
            inference_delay,
            execution_horizon,
            schedule,
            max_guidance_weight,
            executed_steps,
            control_period_s,
        } = opts;
        let ad = info.policy.action_dim;
        let prev = prev_chunk.ok_or_else(|| {
            bad(
                RtcPart::PrevChunk(ChunkPart::Whole),
                "is required (the previous chunk, robot units; only a Control stream may leave \
                 it empty, for the chunk it was last answered)"
                    .into(),
            )
        })?;
        check_chunk(&prev, ChunkHorizon::UpTo, info, &|p, rule| {
            bad(RtcPart::PrevChunk(p), rule)
        })?;
        let l = prev.horizon;
        if executed_steps >= l {
            return Err(bad(
                RtcPart::ExecutedSteps,
                format!(
                    "must be below the previous chunk's {l} steps (something must be left to \
                     execute), got {executed_steps}"
                ),
            ));
        }
        let len = l - executed_steps;
        let delay = inference_delay.unwrap_or(0);
        if delay > len {
            return Err(bad(
                RtcPart::InferenceDelay,
                format!(
                    "must be at most the left-over's {len} steps (prev_chunk's {l} minus \
                     executed_steps {executed_steps}), got {delay}"
                ),
            ));
        }
        let max_w = check_scalars(max_guidance_weight, control_period_s, &bad)?;
        let execution_horizon = match execution_horizon {
            0 => DEFAULT_EXECUTION_HORIZON,
            h => h,
        };
        Ok(Rtc {
            left_over: prev.values[executed_steps * ad..].to_vec(),
            len,
            config: RtcConfig {
                schedule,
                inference_delay: delay,
                execution_horizon,
                max_guidance_weight: max_w,
            },
        })
    }

    /// The report of an answer guided by this.
    pub fn report(&self) -> RtcReport {
        RtcReport {
            guided: true,
            inference_delay: self.config.inference_delay,
            execution_horizon: self.config.execution_horizon.min(self.len),
            left_over: self.len,
            reason: String::new(),
        }
    }

    pub fn config(&self) -> &RtcConfig {
        &self.config
    }
}

/// The rules that need no previous chunk (checked on every step, a stream's first
/// unguided one too); returns the guidance weight cap.
fn check_scalars(
    max_guidance_weight: Option<f32>,
    period: f32,
    bad: &dyn Fn(RtcPart, String) -> EngineError,
) -> Result<f32, EngineError> {
    let max_w = max_guidance_weight.unwrap_or(DEFAULT_MAX_GUIDANCE_WEIGHT);
    if !(max_w.is_finite() && max_w > 0.0) {
        return Err(bad(
            RtcPart::MaxGuidanceWeight,
            format!("must be finite and > 0, got {max_w}"),
        ));
    }
    if !(period.is_finite() && period >= 0.0) {
        return Err(bad(
            RtcPart::ControlPeriod,
            format!("must be finite and >= 0 (0 = unknown), got {period}"),
        ));
    }
    Ok(max_w)
}

/// A robot stream's RTC memory: the chunk it was last answered and its recent step
/// latencies, for an `rtc` that leaves `prev_chunk` or `inference_delay` to the server.
#[derive(Debug, Clone, Default)]
pub struct RtcStream {
    last: Option<ChunkInput>,
    latencies: VecDeque<Duration>,
}

/// What a stream makes of one step's `rtc`.
#[derive(Debug)]
pub enum StreamRtc {
    /// Guide with this.
    Guided(Rtc),
    /// Sample without guidance (no previous answer yet), reporting this.
    Unguided(RtcReport),
}

impl RtcStream {
    /// Fills in what `opts` leaves to the stream and validates: an empty `prev_chunk` is the
    /// last answer (none yet: unguided, as LeRobot without a left-over); a missing
    /// `inference_delay` is `ceil(max recent latency / control_period_s)`, at most the
    /// left-over (0 without a period or a latency yet).
    pub fn resolve(
        &self,
        mut opts: RtcOptions,
        info: &EngineInfo,
        names: &dyn FieldNames,
    ) -> Result<StreamRtc, EngineError> {
        if opts.prev_chunk.is_none() {
            match &self.last {
                Some(last) => opts.prev_chunk = Some(last.clone()),
                None => {
                    let bad = |part, rule: String| {
                        EngineError::invalid(names.name(Field::Rtc(part)), rule)
                    };
                    // executed_steps and inference_delay are rules about a previous
                    // chunk, which there is none of yet.
                    check_scalars(opts.max_guidance_weight, opts.control_period_s, &bad)?;
                    return Ok(StreamRtc::Unguided(RtcReport {
                        reason: "no previous chunk on this stream yet: sampled without \
                                 guidance"
                            .into(),
                        ..RtcReport::default()
                    }));
                }
            }
        }
        if opts.inference_delay.is_none() {
            let left = opts
                .prev_chunk
                .as_ref()
                .map_or(0, |p| p.horizon.saturating_sub(opts.executed_steps));
            opts.inference_delay = Some(self.estimate(opts.control_period_s).min(left));
        }
        Rtc::new(opts, info, names).map(StreamRtc::Guided)
    }

    /// `ceil(max of the recent latencies / period)`; 0 without either.
    pub fn estimate(&self, period_s: f32) -> usize {
        let Some(max) = self.latencies.iter().max() else {
            return 0;
        };
        if !(period_s.is_finite() && period_s > 0.0) {
            return 0;
        }
        (max.as_secs_f64() / period_s as f64).ceil() as usize
    }

    /// Records one answered step: its chunk (robot units, `[horizon, action_dim]`) and how
    /// long it took.
    pub fn answered(&mut self, chunk: ChunkInput, latency: Duration) {
        self.last = Some(chunk);
        if self.latencies.len() == LATENCY_WINDOW {
            self.latencies.pop_front();
        }
        self.latencies.push_back(latency);
    }
}

#[cfg(test)]
mod tests {
    // Each rejection is tested once, at the contract: `tests/validation.rs`'s table.
    use super::*;
    use crate::engine::fields::PlainNames;

    fn info() -> EngineInfo {
        EngineInfo::example_pi0(1000)
    }

    fn prev(l: usize) -> ChunkInput {
        ChunkInput {
            horizon: l,
            action_dim: 7,
            values: (0..l * 7).map(|i| i as f32).collect(),
        }
    }

    #[test]
    fn the_left_over_starts_after_the_executed_steps() {
        let r = Rtc::new(
            RtcOptions {
                prev_chunk: Some(prev(20)),
                executed_steps: 5,
                inference_delay: Some(3),
                ..RtcOptions::default()
            },
            &info(),
            &PlainNames,
        )
        .unwrap();
        assert_eq!(r.len, 15);
        assert_eq!(r.left_over[0], 35.0);
        assert_eq!(r.left_over.len(), 15 * 7);
        assert_eq!(r.config.execution_horizon, DEFAULT_EXECUTION_HORIZON);
        assert_eq!(r.config.max_guidance_weight, 10.0);
        let rep = r.report();
        assert_eq!(
            (rep.inference_delay, rep.execution_horizon, rep.left_over),
            (3, 10, 15)
        );
    }

    #[test]
    fn a_stream_remembers_its_last_chunk_and_estimates_the_delay() {
        let mut s = RtcStream::default();
        let o = RtcOptions {
            control_period_s: 0.1,
            ..RtcOptions::default()
        };
        let StreamRtc::Unguided(rep) = s.resolve(o.clone(), &info(), &PlainNames).unwrap() else {
            panic!("guided without a previous chunk")
        };
        assert!(!rep.guided && rep.reason.contains("no previous chunk"));
        // The rules that need no previous chunk hold on the first step too.
        let bad_w = RtcOptions {
            max_guidance_weight: Some(f32::NAN),
            ..o.clone()
        };
        let e = s
            .resolve(bad_w, &info(), &PlainNames)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("rtc.max_guidance_weight: must be finite and > 0"),
            "{e}"
        );
        s.answered(prev(50), Duration::from_millis(150));
        s.answered(prev(50), Duration::from_millis(230));
        s.answered(prev(50), Duration::from_millis(90));
        assert_eq!(s.estimate(0.1), 3);
        assert_eq!(s.estimate(0.0), 0);
        let StreamRtc::Guided(r) = s.resolve(o, &info(), &PlainNames).unwrap() else {
            panic!("unguided with a previous chunk")
        };
        assert_eq!((r.len, r.config.inference_delay), (50, 3));
        // The window forgets: 100 fast steps later the slow one is gone.
        for _ in 0..LATENCY_WINDOW {
            s.answered(prev(50), Duration::from_millis(10));
        }
        assert_eq!(s.estimate(0.1), 1);
        // The estimate never exceeds the left-over.
        let tight = RtcOptions {
            executed_steps: 49,
            control_period_s: 0.001,
            ..RtcOptions::default()
        };
        let StreamRtc::Guided(r) = s.resolve(tight, &info(), &PlainNames).unwrap() else {
            panic!()
        };
        assert_eq!((r.len, r.config.inference_delay), (1, 1));
    }
}
