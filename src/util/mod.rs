//! Support used by every layer: seeded random streams, the ordered worker pool,
//! progress reporting, run-time SIMD dispatch and a fixed-order sum of squares. Nothing
//! here knows about checkpoints or the method.
pub mod pipeline;
pub mod progress;
pub mod rng;
pub mod simd;
pub mod sumsq;
