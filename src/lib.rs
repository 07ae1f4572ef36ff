//! gctnet: GCT-Net inference in Rust.
pub mod geometry;
