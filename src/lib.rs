//! Decentralized formation control of differential-drive vehicles: the
//! simulation core and the edges that drive it.
//!
//! [`core`] is the model of `model.md`, pure and deterministic. [`headless`]
//! runs a scenario to CSV and SVG without a server.

pub mod core;
pub mod headless;
