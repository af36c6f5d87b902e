//! The openpi front end: a websocket endpoint speaking the protocol of openpi's
//! `WebsocketPolicyServer`, so robots running `openpi-client` (`WebsocketClientPolicy`)
//! can use this server unchanged.
//!
//! Protocol: on connect one binary msgpack frame of metadata; then lockstep, one binary
//! msgpack-numpy observation in, one msgpack response out (`actions` `[H, action_dim]`
//! `<f4`, `policy_timing`, `server_timing`, `deliberation`). An error is a text frame
//! with the message and the connection stays usable. `GET /healthz` on the same port.
//!
//! Invariants: like `api`, this is a front end over [`crate::engine::Engine`]:
//! it decodes and validates into [`RawObservation`] + [`ActOptions`] (every rule names the
//! openpi key) and calls `Engine::act` through the same queue as gRPC. A frame's structure
//! is checked before it is built ([`codec::check`] with [`frame_limits`]); decoding runs on
//! the blocking pool and inference in a spawned task, so the socket keeps answering pings
//! while the model works.

pub mod clutch;
pub mod codec;
pub mod mapping;
pub mod names;
pub mod observation;
pub mod server;

pub use clutch::ConnClutch;
pub use mapping::{parse_camera_override, Mapping, OpenpiOptions, Preset, RTC_KEY};
pub use names::OpenpiNames;
pub use observation::{
    decode_observation, frame_limits, Decoded, ELEMENTS_PER_KEY, EXTRA_KEYS, MAX_DEPTH,
};
