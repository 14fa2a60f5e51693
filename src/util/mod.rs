//! Support used by every layer: seeded random streams, the ordered worker pool and
//! progress reporting. Nothing here knows about checkpoints or the method.
pub mod pipeline;
pub mod progress;
pub mod rng;
