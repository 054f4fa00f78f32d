//! Decentralized formation control of differential-drive vehicles.
pub mod core;
