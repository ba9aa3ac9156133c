//! Network building blocks, each a plain struct of tensors whose constructor names its
//! parameters under a `VarStore` path, so the same code initialises or loads weights.

pub mod critic;
pub mod dropout;
pub mod flops;
pub mod glimpse;
pub mod lstm;
pub mod network;
pub mod norm;
pub mod policy_head;
pub mod tanh_gaussian;
pub mod transformer;
pub mod vit;
