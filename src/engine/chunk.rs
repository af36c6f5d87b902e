//! An action chunk as a client sends it (Compare's pairs, RTC's previous chunk) and the one
//! copy of its rules.

use super::error::EngineError;
use super::fields::ChunkPart;
use super::types::EngineInfo;

/// An action chunk as a client sends it: `[horizon, action_dim]` row-major, robot units.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkInput {
    pub horizon: usize,
    pub action_dim: usize,
    pub values: Vec<f32>,
}

/// How long a chunk may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ChunkHorizon {
    /// Exactly the model's horizon (a Compare candidate).
    Full,
    /// 1 up to the model's horizon (RTC's previous chunk: what is left of it).
    UpTo,
}

/// Checks a real-unit chunk against the model's shape: its horizon by `rule`, the model's
/// action dim, `horizon * action_dim` finite values. `bad` names the part.
pub(crate) fn check_chunk(
    chunk: &ChunkInput,
    rule: ChunkHorizon,
    info: &EngineInfo,
    bad: &dyn Fn(ChunkPart, String) -> EngineError,
) -> Result<(), EngineError> {
    let (h, ad) = (info.policy.horizon, info.policy.action_dim);
    let l = chunk.horizon;
    match rule {
        ChunkHorizon::Full if l != h => {
            return Err(bad(
                ChunkPart::Horizon,
                format!("must be the model's horizon {h}, got {l}"),
            ));
        }
        ChunkHorizon::UpTo if l == 0 || l > h => {
            return Err(bad(
                ChunkPart::Horizon,
                format!("must be in 1..={h} (the model's horizon), got {l}"),
            ));
        }
        _ => {}
    }
    if chunk.action_dim != ad {
        return Err(bad(
            ChunkPart::ActionDim,
            format!(
                "must be the model's action_dim {ad}, got {}",
                chunk.action_dim
            ),
        ));
    }
    if chunk.values.len() != l * ad {
        return Err(bad(
            ChunkPart::Values,
            format!(
                "must hold horizon*action_dim = {l}*{ad} = {} values, got {}",
                l * ad,
                chunk.values.len()
            ),
        ));
    }
    if let Some(i) = chunk.values.iter().position(|v| !v.is_finite()) {
        return Err(bad(
            ChunkPart::Values,
            format!("must be finite, got {} at index {i}", chunk.values[i]),
        ));
    }
    Ok(())
}
