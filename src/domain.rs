//! Domain types shared by the layers that must not depend on each other: an observation as
//! a client or a dataset gives it (the model preprocesses it; the front ends and `dataset`
//! build it). A leaf.

/// The pixels of one camera image as a client sends them.
#[derive(Debug, Clone)]
pub enum Pixels {
    /// HWC row-major RGB8.
    Rgb8 {
        height: u32,
        width: u32,
        data: Vec<u8>,
    },
    /// A JPEG or PNG file.
    Encoded(Vec<u8>),
}

/// One camera image, named by its short camera name.
#[derive(Debug, Clone)]
pub struct RawImage {
    pub camera: String,
    pub pixels: Pixels,
}

/// An observation in the client's units: raw state, images, instruction or token ids.
#[derive(Debug, Clone, Default)]
pub struct RawObservation {
    pub images: Vec<RawImage>,
    /// Raw (unnormalized) state, real dims.
    pub state: Vec<f32>,
    pub instruction: String,
    /// Token ids; when non-empty they replace the tokenized instruction.
    pub token_ids: Vec<u32>,
}
