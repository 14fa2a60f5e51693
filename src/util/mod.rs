//! Support used by every layer: seeded random streams, the ordered worker pool,
//! progress reporting and run-time SIMD dispatch. Nothing here knows about checkpoints or the method.
pub mod pipeline;
pub mod progress;
pub mod rng;
pub mod simd;
