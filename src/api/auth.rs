//! Bearer-token authentication.
//!
//! The caller identity an authenticated request carries in its extensions. Contexts are
//! bound to it: another identity asking for the same context id gets NOT_FOUND.

use std::sync::Arc;

/// Who made a request, as the auth layer established it (the token's name, never the
/// token itself). Absent when auth is off.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Identity(pub Arc<str>);
