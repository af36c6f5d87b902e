//! The paper's method over plain values, with no model, no engine and no network: the DTW
//! uncertainty and the medoid ([`dtw`]), the seeded noise rows ([`noise`]), the critic's
//! knockout bracket ([`tournament`]) and the threshold calibration with its rules and its
//! file ([`calibration`], the one part that touches the disk). The engine runs them per
//! request; the jobs (`calibrate`, `eval-clutch`, `eval-critic`) run the same functions
//! offline. A leaf.

pub mod calibration;
pub mod dtw;
pub mod noise;
pub mod tournament;
