//! How openpi clients see the engine's field names in error messages.

use super::mapping::RTC_KEY;
use crate::engine::fields::{plain_name, rtc_part};
use crate::engine::{Field, FieldNames};

/// How openpi clients see field names: clutch settings are query keys, observation parts
/// the keys that fed them.
#[derive(Debug, Clone, Default)]
pub struct OpenpiNames {
    /// The key of each image of the observation, in its order.
    pub image_keys: Vec<String>,
    /// The state keys, joined with ` + `.
    pub state: String,
    pub prompt: String,
}

impl FieldNames for OpenpiNames {
    fn name(&self, field: Field) -> String {
        match field {
            Field::Images => "observation (images)".into(),
            Field::Image { index, .. } => self
                .image_keys
                .get(index)
                .cloned()
                .unwrap_or_else(|| format!("image {index}")),
            Field::State => self.state.clone(),
            Field::StateValue(i) => format!("{}[{i}]", self.state),
            Field::Instruction => self.prompt.clone(),
            Field::Threshold
            | Field::Percentile
            | Field::NumCandidates
            | Field::NumSteps
            | Field::Selector => format!("query {}", plain_name(field)),
            Field::Rtc(part) => format!("{RTC_KEY}/{}", rtc_part(part)),
            other => plain_name(other),
        }
    }
}
