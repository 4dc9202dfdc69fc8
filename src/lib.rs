//! Gated VLA-Cache: an OpenVLA-family policy served fast, with the paper's key/value reuse
//! for static, task-irrelevant patches and a confidence gate that drops the cache.
//!
//! Data flows one way: frame -> [`preprocess`] -> [`policy`] plan -> [`model`] forward ->
//! [`action`] -> [`runtime`] guard and step record -> [`msgs`] message. The front ends
//! ([`node`], [`replay`], [`sim`], [`bench`](mod@bench), the `gvla` CLI) sit on [`runtime`].

#[macro_use]
mod text_enum;

pub mod action;
pub mod bench;
pub mod fixtures;
pub mod kernels;
pub mod model;
pub mod msgs;
pub mod node;
pub mod plots;
pub mod policy;
pub mod preprocess;
pub mod replay;
pub mod ros;
pub mod runtime;
pub mod sim;
pub mod synthetic;
pub mod threads;
pub mod train;
