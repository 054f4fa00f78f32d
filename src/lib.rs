//! Decentralized formation control of differential-drive vehicles: the
//! simulation core and the edges that drive it.
//!
//! [`core`] is the model of `model.md`, pure and deterministic. [`headless`]
//! runs a scenario to CSV and SVG without a server. [`server`] hosts many
//! sessions behind HTTP and WebSocket.

// `!(x > 0.0)` is used on purpose: it rejects NaN along with the small values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod core;
pub mod headless;
pub mod server;
pub mod recorder;
