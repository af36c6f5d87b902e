//! Key prefixes of the checkpoints' towers in `model.safetensors` (LeRobot's module names),
//! shared by the loaders and the placement rule.

/// PI's SigLIP vision tower.
pub const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
/// PI's Gemma VLM.
pub const VLM: &str = "paligemma_with_expert.paligemma.model.language_model";
/// PI's Gemma action expert.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
/// PI's projector from SigLIP to the VLM.
pub const PROJECTOR: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
/// Every SmolVLA tensor but the policy's own projections lives under this prefix (the
/// placement's bf16 rule reads it).
pub const SMOLVLA: &str = "vlm_with_expert.";
