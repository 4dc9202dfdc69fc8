//! What to reuse and when: the three VLA-Cache stages, the margin gate, the FLOPs count,
//! and the engine that runs one control step.

pub mod cache_config;
pub mod engine;
pub mod flops;
pub mod gate;
pub mod knobs;
pub mod layer_schedule;
pub mod patch_anchors;
pub mod scene_gate;
pub mod static_patches;
pub mod step_report;
pub mod sweep;
pub mod task_relevance;
pub mod threshold;

pub use cache_config::{
    CacheConfig, CacheMode, CacheOverrides, GateMode, GatedRun, StaticReference, ThresholdMode,
};
pub use engine::{Engine, EngineConfig};
pub use step_report::{CacheState, Latency, StepReport};
pub use sweep::{RunSpec, Sweep};
