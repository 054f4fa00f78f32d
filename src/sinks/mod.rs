//! The consumers of a session's states and events, each a [`Sink`]:
//! [`hub`] for our WebSocket viewers and the HTTP routes, [`recorder`] for
//! MCAP files. A new consumer is a new module here and a line where the
//! registry attaches sinks to a session.
//!
//! [`Sink`]: crate::session::Sink

pub mod hub;
pub mod recorder;
