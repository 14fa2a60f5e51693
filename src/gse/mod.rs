//! The GSE method itself, shared by every verb: the adapter format, the per-target
//! initialization, parameter budgets and the layer's forward/backward pass.
pub mod adapter;
pub mod budget;
pub mod init;
pub mod layer;
