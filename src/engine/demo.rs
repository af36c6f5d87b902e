//! The embedded demo model's start-up calibration, and the synthetic observations it and
//! the warm-up use.

use std::cell::RefCell;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::clutch::{ActPlan, Deliberate};
use super::config::DemoCalibration;
use super::error::EngineError;
use super::protocol::{Acted, Command, Whose};
use super::request::Noise;
use super::types::Pick;
use super::worker::Worker;
use crate::domain::{Pixels, RawImage, RawObservation};
use crate::method::calibration::{Calibration, DEFAULT_PERCENTILE};
use crate::model::{PolicyInfo, Preprocessor};

/// An observation with every camera at the model's image size: pixel `i` of each image is
/// `pixel(i)` and state value `j` is `state(j)`.
pub(crate) fn observation(
    policy: &PolicyInfo,
    instruction: &str,
    mut pixel: impl FnMut(usize) -> u8,
    mut state: impl FnMut(usize) -> f32,
) -> Result<RawObservation, EngineError> {
    let side = u32::try_from(policy.image_size).map_err(|_| {
        EngineError::Internal(format!("image size {} out of range", policy.image_size))
    })?;
    let len = policy.image_size * policy.image_size * 3;
    let images = policy
        .cameras
        .iter()
        .map(|camera| RawImage {
            camera: camera.clone(),
            pixels: Pixels::Rgb8 {
                height: side,
                width: side,
                data: (0..len).map(&mut pixel).collect(),
            },
        })
        .collect();
    Ok(RawObservation {
        images,
        state: (0..policy.state_dim).map(&mut state).collect(),
        instruction: instruction.into(),
        token_ids: Vec::new(),
    })
}

/// Computes the demo calibration: random images and states from `demo.seed`, one prefill
/// and two samples each (default steps), the DTW of the pair.
pub(crate) async fn calibration(
    worker: &Worker,
    policy: &PolicyInfo,
    preprocessor: &Preprocessor,
    demo: DemoCalibration,
) -> Result<Calibration, EngineError> {
    let start = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(demo.seed);
    let mut values = Vec::with_capacity(demo.observations);
    for k in 0..demo.observations.max(1) {
        // One stream in the order images, state, noise seed.
        let shared = RefCell::new(&mut rng);
        let obs = observation(
            policy,
            &format!("demo calibration {k}"),
            |_| shared.borrow_mut().random::<u8>(),
            |_| shared.borrow_mut().random_range(-1.0f32..1.0),
        )?;
        let noise = Noise::Seed(rng.random());
        let obs = preprocessor.preprocess(&obs)?;
        let acted: Acted = worker
            .call(
                Command::Act {
                    obs,
                    preprocess_us: 0,
                    steps: policy.default_steps,
                    noise,
                    plan: ActPlan::Auto {
                        threshold: f32::INFINITY,
                        deliberation: Deliberate {
                            candidates: 2,
                            pick: Pick::Medoid,
                        },
                    },
                    keep: false,
                    rtc: None,
                },
                Whose {
                    deadline: None,
                    tenant: "demo".into(),
                },
            )
            .await?;
        values.push(acted.deliberation.uncertainty);
    }
    let steps = u32::try_from(policy.default_steps).unwrap_or(u32::MAX);
    let cal = Calibration::from_samples(&values, steps, "embedded demo model (random weights)")
        .map_err(|e| EngineError::Internal(format!("cannot build the demo calibration: {e}")))?;
    tracing::warn!(
        observations = values.len(),
        p50 = cal.threshold_at(50.0),
        p80 = cal.threshold_at(DEFAULT_PERCENTILE),
        "DEMO CALIBRATION: computed in {:?} from synthetic random observations of the demo \
         model; its thresholds are meaningless for a real policy (pass --calibration FILE)",
        start.elapsed()
    );
    Ok(cal)
}
