//! The JSON of the API and of the recordings: the spec, state frames,
//! events, WebSocket messages, recording status. One room below everything
//! that speaks (the session, the sinks, the HTTP edge), so that data flows
//! one way. Converted from the core's types by hand; the core's types are
//! not shaped by JSON, and everything the wire can express is checked here
//! or by the core.

pub mod binary;
pub mod conform;
mod error_code;
mod events;
mod experiment;
mod history;
mod http;
mod imperfect;
mod params;
mod recording;
mod requests;
mod spec;
mod state;
mod ws;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use formation_core::Vec2;

pub use error_code::ErrorCode;
pub use events::*;
pub use experiment::*;
pub use history::*;
pub use http::*;
pub use imperfect::*;
pub use params::*;
pub use recording::*;
pub use requests::*;
pub use spec::*;
pub use state::*;
pub use ws::*;

/// A point or vector in the plane, world units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct V2 {
    pub x: f64,
    pub y: f64,
}

impl From<Vec2> for V2 {
    fn from(v: Vec2) -> Self {
        V2 { x: v.x, y: v.y }
    }
}

impl From<V2> for Vec2 {
    fn from(v: V2) -> Self {
        Vec2::new(v.x, v.y)
    }
}
